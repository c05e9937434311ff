//! Passages the lattice does not keep: when the plant and its target lie in different components
//! of the lattice's free space, whether they are connected in the world all the same, through a
//! passage too narrow for this lattice, and which lattice would keep it.
//!
//! The world is looked at through finer lattices over the same box (2, 3, … times the cells along
//! every axis, as long as they stay within [`MAX_FINE_NEURONS`] and all of them together within
//! [`MAX_CHECKS`] obstacle tests), with the same coverage rule and
//! no clearance (a clearance never changes how free space is connected). The first one on which
//! plant and target are connected names the `cells` that keep the passage, and its path from the
//! plant to the target names where the passage is: where it leaves the plant's component of the
//! coarse lattice.

use super::error::{ModelError, Passage};
use super::freespace::FreeSpace;
use super::grid::{Discretization, Lattice};
use super::interneuron::home;
use super::obstacles::{Coverage, Obstacle, Obstacles};

/// The most neurons a finer lattice of the diagnosis may have (its coverage costs one obstacle
/// test per neuron and obstacle).
pub const MAX_FINE_NEURONS: usize = 1 << 20;

/// Refinement factors tried, at most.
pub const MAX_FACTOR: usize = 8;

/// The most obstacle tests (neurons × obstacles, over every finer lattice tried) one diagnosis
/// may make: it runs on a target's first tick, so its cost is bounded like a request's.
pub const MAX_CHECKS: u64 = 1 << 26;

/// The cells of `disc` when it is a lattice over its box (`None` for an irregular
/// discretization, which has no finer lattice of its kind).
fn lattice_cells(disc: &dyn Discretization) -> Option<Vec<usize>> {
    let cells: Vec<usize> = (0..disc.dim())
        .map(|a| ((disc.upper()[a] - disc.lower()[a]) / disc.spacing()[a]).round() as usize)
        .collect();
    let len = cells
        .iter()
        .try_fold(1usize, |acc, &k| acc.checked_mul(k))?;
    (len == disc.len() && cells.iter().all(|&k| k > 0)).then_some(cells)
}

/// Where `state` and `target` (checked points of `disc`'s box, in different components of its
/// free space) are joined in the world: a [`ModelError::Passage`] naming the passage and the cells
/// that keep it, or `None` when no finer lattice within the limits joins them.
pub fn diagnose(
    disc: &dyn Discretization,
    obstacles: &Obstacles,
    coverage: Coverage,
    state: &[f64],
    target: &[f64],
) -> Option<ModelError> {
    let cells = lattice_cells(disc)?;
    let n = disc.dim();
    let mut bare: Option<(Option<FreeSpace>, Option<usize>)> = None;
    let zero = vec![0.0; n];
    let mut checks: u64 = 0;
    for k in 2..=MAX_FACTOR {
        let fine_cells: Vec<usize> = cells.iter().map(|c| c * k).collect();
        let neurons = fine_cells
            .iter()
            .try_fold(1usize, |acc, &c| acc.checked_mul(c))?;
        checks =
            checks.saturating_add((neurons as u64).saturating_mul(obstacles.items().len() as u64));
        if neurons > MAX_FINE_NEURONS || checks > MAX_CHECKS {
            return None;
        }
        let fine = Lattice::new(disc.lower(), disc.upper(), &fine_cells, false).ok()?;
        let layout = obstacles.layout(&fine, 0.0, &zero, coverage);
        let Ok(fs) = FreeSpace::with_layout(&fine, &layout) else {
            continue;
        };
        let (Some(s), Some(t)) = (
            home(&fine, &fs, state).and_then(|i| fs.slot(i)),
            home(&fine, &fs, target).and_then(|i| fs.slot(i)),
        ) else {
            continue;
        };
        if fs.component(s) != fs.component(t) {
            continue;
        }
        let path = shortest(&fs, s, t);
        // where the fine path crosses from the plant's component of the coarse lattice (without
        // a clearance, whose band would hide where the walls are) into another: halfway between
        // its last point in the first and its first point in the second (points in silent coarse
        // cells, the passage itself, belong to neither)
        let (bare, bare_start) = bare.get_or_insert_with(|| {
            let fs0 =
                FreeSpace::with_layout(disc, &obstacles.layout(disc, 0.0, &zero, coverage)).ok();
            let start = fs0.as_ref().and_then(|f| {
                home(disc, f, state)
                    .and_then(|i| f.slot(i))
                    .map(|a| f.component(a))
            });
            (fs0, start)
        });
        let mut c = vec![0.0; n];
        let mut last = fine.centre_vec(fs.neuron(s));
        let mut near = fine.centre_vec(fs.neuron(t));
        if let Some(bare) = bare.as_ref() {
            for &a in &path {
                fine.centre(fs.neuron(a), &mut c);
                let coarse = disc.nearest(&c).min(disc.len() - 1);
                match bare.slot(coarse).map(|b| bare.component(b)) {
                    Some(comp) if Some(comp) == *bare_start => last.copy_from_slice(&c),
                    Some(_) => {
                        near = (0..n).map(|d| 0.5 * (last[d] + c[d])).collect();
                        break;
                    }
                    None => {}
                }
            }
        }
        return Some(ModelError::Passage(Box::new(Passage {
            near: near.iter().map(|x| (x * 1e4).round() / 1e4).collect(),
            between: nearest_obstacles(obstacles, &near),
            cells: cells.clone(),
            keep: fine_cells,
        })));
    }
    None
}

/// The slots of a shortest path (in connections) from `s` to `t` on `fs` (connected).
fn shortest(fs: &FreeSpace, s: usize, t: usize) -> Vec<usize> {
    let mut parent = vec![u32::MAX; fs.len()];
    parent[s] = s as u32;
    let mut queue = std::collections::VecDeque::from([s]);
    while let Some(a) = queue.pop_front() {
        if a == t {
            break;
        }
        for &b in fs.neighbours(a) {
            if parent[b as usize] == u32::MAX {
                parent[b as usize] = a as u32;
                queue.push_back(b as usize);
            }
        }
    }
    let mut path = vec![t];
    let mut a = t;
    while a != s && parent[a] != u32::MAX {
        a = parent[a] as usize;
        path.push(a);
    }
    path.reverse();
    path
}

/// The two obstacles nearest to `p`, named as the request names them (`world.obstacles[i]`, the
/// occupancy grid).
fn nearest_obstacles(obstacles: &Obstacles, p: &[f64]) -> String {
    let mut by_distance: Vec<(f64, String)> = obstacles
        .items()
        .iter()
        .enumerate()
        .map(|(i, o)| match o {
            Obstacle::Box { lower, upper } => {
                let d2: f64 = (0..p.len())
                    .map(|a| (lower[a] - p[a]).max(p[a] - upper[a]).max(0.0).powi(2))
                    .sum();
                (d2.sqrt(), format!("world.obstacles[{i}]"))
            }
            Obstacle::Ball { center, radius } => (
                (super::grid::dist(p, center) - radius).max(0.0),
                format!("world.obstacles[{i}]"),
            ),
            Obstacle::Grid(_) => (0.0, "the occupancy grid".to_string()),
        })
        .collect();
    by_distance.sort_by(|a, b| a.0.total_cmp(&b.0));
    by_distance.dedup_by(|a, b| a.1 == b.1);
    by_distance
        .into_iter()
        .take(2)
        .map(|(_, name)| name)
        .collect::<Vec<_>>()
        .join(" and ")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_slit_narrower_than_the_lattice_keeps_is_named_with_the_cells_that_keep_it() {
        // a wall across the unit square at x in [0.45, 0.55] with a slit 0.06 wide at y = 0.5:
        // on 10 cells per axis no centre lies in the slit, on 20 one column does
        let wall = |lo: f64, hi: f64| Obstacle::cuboid(&[0.45, lo], &[0.55, hi]);
        let l = Lattice::unit(2, 10).unwrap();
        let obs = Obstacles::new(
            l.lower(),
            l.upper(),
            vec![wall(0.0, 0.495), wall(0.555, 1.0)],
        )
        .unwrap();
        let layout = obs.layout(&l, 0.0, &[0.0, 0.0], Coverage::Connected);
        let fs = FreeSpace::with_layout(&l, &layout).unwrap();
        assert_eq!(fs.component_count(), 2);
        let e = diagnose(&l, &obs, Coverage::Connected, &[0.1, 0.5], &[0.9, 0.5]).unwrap();
        let ModelError::Passage(p) = &e else {
            panic!("{e}");
        };
        let Passage {
            near,
            between,
            keep,
            ..
        } = p.as_ref();
        assert!(keep.iter().all(|&k| k % 10 == 0 && k > 10), "{e}");
        assert!(
            (near[1] - 0.525).abs() < 0.1 && (near[0] - 0.5).abs() < 0.1,
            "{e}"
        );
        assert!(between.contains("[0]") && between.contains("[1]"), "{e}");
        // the lattice it names does keep the passage
        let fine = Lattice::new(&[0.0, 0.0], &[1.0, 1.0], keep, false).unwrap();
        let layout = obs.layout(&fine, 0.0, &[0.0, 0.0], Coverage::Connected);
        assert_eq!(
            FreeSpace::with_layout(&fine, &layout)
                .unwrap()
                .component_count(),
            1
        );
        // a wall without a slit: no passage at any resolution
        let closed = Obstacles::new(l.lower(), l.upper(), vec![wall(0.0, 1.0)]).unwrap();
        let layout = closed.layout(&l, 0.0, &[0.0, 0.0], Coverage::Connected);
        assert_eq!(
            FreeSpace::with_layout(&l, &layout)
                .unwrap()
                .component_count(),
            2
        );
        assert!(diagnose(&l, &closed, Coverage::Connected, &[0.1, 0.5], &[0.9, 0.5]).is_none());
    }
}
