//! Robots that avoid each other: the other members of a fleet as moving obstacles in one
//! robot's field, the paper's obstacles that change online (Sec. 3.1) on a world the fleet
//! shares.
//!
//! **What a robot treats as an obstacle.** Every other member is a *hole*: the neurons whose
//! centres lie within `Rb = r_i + r_j + s_i + s_j + h/2` of the member's latest state fall
//! silent for this robot alone — `r` the radii, `s` each robot's longest step between two of its
//! ticks (the overlay assumes neither moves farther before the next one; the longest, not the
//! last, so that a hole does not grow and shrink as a robot starts and stops), `h` the largest
//! spacing (a plant strays about that far from the centre lines it steers along). The world's
//! own obstacles are already inflated by the robot's radius (its clearance), so the field lives
//! in the robot's configuration space.
//!
//! **Ties.** No robot ever waits for another: its field has no rest point short of its target
//! (the minimum principle holds in the window as in the shared field), so where two robots
//! block each other each is led around the other's hole, by the side on which its own field
//! falls off faster, and exact ties go to the lattice's order of neighbours. In a crowd robots
//! can still circle one another for a while (a livelock the scenarios measure, not a deadlock).
//!
//! **The overlay.** The shared target field stays as it is; around the robot, in a window of
//! about twice the largest hole, the equilibrium is relaxed again with the holes as Neumann
//! walls and the shared field held fixed on the window's border: the same equation
//! (`(L + λ) σ` equal to the shared field's own right-hand side, row by row), solved exactly by a
//! small sparse factor. So every neuron of the window but the target's has a lower neighbour (the
//! minimum principle, as in the shared field), the robot is led around the holes, and beyond the
//! window nothing changes. Holes become hills over the window's highest activity, higher towards
//! the member's centre, so a robot that finds itself inside one is led out, away from it. A tick
//! with no hole in its window costs one scan of the members and nothing else.

use super::error::ModelError;
use super::freespace::FreeSpace;
use super::grid::{dist, Discretization};
use std::sync::Arc;

/// Another member of the fleet as one robot sees it.
#[derive(Debug, Clone, PartialEq)]
pub struct Member {
    /// Its latest state.
    pub centre: Vec<f64>,
    /// Its radius (state units).
    pub radius: f64,
    /// The longest step it has made between two of its ticks.
    pub step: f64,
}

/// What one tick of a member sees of its fleet.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Seen {
    /// The longest step this member has made between two of its ticks.
    pub step: f64,
    /// The other members that may matter here.
    pub others: Vec<Member>,
}

/// Which members matter to a tick: `near(own step, centre, radius, step)`.
pub type Near<'a> = &'a dyn Fn(f64, &[f64], f64, f64) -> bool;

/// A member's view of its fleet: where it records its latest state and finds the others'.
pub trait FleetView: Send + Sync {
    /// Records `state` as this member's latest and returns the other members `near` keeps.
    fn observe(&self, state: &[f64], near: Near<'_>) -> Seen;
}

/// Largest window, in neurons: a window is shrunk to stay within it (higher dimensions).
pub const MAX_WINDOW: usize = 1 << 14;

/// One robot's overlay of the other members on its world's field.
pub struct Overlay {
    fleet: Arc<dyn FleetView>,
    radius: f64,
    /// Per slot: the tick that last put it in a window, and its index there.
    stamp: Vec<u32>,
    index: Vec<u32>,
    tick: u32,
    /// The overlaid field, the target field it was copied from, and the slots the last
    /// overlay wrote: a tick puts those back and writes its window, instead of copying the
    /// whole field.
    out: Option<Arc<Vec<f64>>>,
    out_base: Option<Arc<Vec<f64>>>,
    touched: Vec<u32>,
}

impl std::fmt::Debug for Overlay {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Overlay")
            .field("radius", &self.radius)
            .finish_non_exhaustive()
    }
}

/// A hole: the points within `reach` of a member's centre.
struct Hole {
    centre: Vec<f64>,
    reach: f64,
}

impl Hole {
    fn distance(&self, c: &[f64]) -> f64 {
        dist(c, &self.centre)
    }

    /// How deep `c` lies in the hole, in (0, 1] (0 = outside).
    fn depth(&self, c: &[f64]) -> f64 {
        let d = self.distance(c);
        if d < self.reach {
            (self.reach - d) / self.reach
        } else {
            0.0
        }
    }
}

impl Overlay {
    /// The overlay of a robot of `radius` (state units) that sees its fleet through `fleet`.
    pub fn new(fleet: Arc<dyn FleetView>, radius: f64) -> Self {
        Overlay {
            fleet,
            radius,
            stamp: Vec::new(),
            index: Vec::new(),
            tick: 0,
            out: None,
            out_base: None,
            touched: Vec::new(),
        }
    }

    /// The robot's radius.
    pub fn radius(&self) -> f64 {
        self.radius
    }

    /// Records `state` with the fleet and returns the robot's field: `base` (the world's field
    /// of the target, over `space`'s slots, with the leak `lambda` of its equation) with the
    /// other members near `state` relaxed in as holes, or `None` when none is near enough to
    /// matter.
    pub fn apply(
        &mut self,
        disc: &dyn Discretization,
        space: &FreeSpace,
        base: &Arc<Vec<f64>>,
        lambda: f64,
        state: &[f64],
    ) -> Result<Option<Arc<Vec<f64>>>, ModelError> {
        let n = disc.dim();
        let h = disc.spacing();
        let h_max = h.iter().cloned().fold(0.0, f64::max);
        let r = self.radius;
        let base_reach = move |own: f64, rj: f64, sj: f64| r + rj + own + sj + 0.5 * h_max;
        let seen = self.fleet.observe(state, &|own, c, rj, sj| {
            // a hole and the window around it (see `window` below)
            dist(state, c) <= 5.0 * base_reach(own, rj, sj) + 4.0 * h_max
        });
        if seen.others.is_empty() || base.len() != space.len() {
            return Ok(None);
        }
        let mut holes = Vec::new();
        let mut window: f64 = 0.0;
        for m in &seen.others {
            if m.centre.len() != n {
                continue;
            }
            let hole = Hole {
                centre: m.centre.clone(),
                reach: base_reach(seen.step, m.radius, m.step),
            };
            let w = 4.0 * hole.reach + 4.0 * h_max;
            if hole.distance(state) <= w + hole.reach {
                window = window.max(w);
                holes.push(hole);
            }
        }
        if holes.is_empty() {
            return Ok(None);
        }
        // a window of at most MAX_WINDOW neurons
        let cells = |w: f64| -> f64 {
            h.iter()
                .map(|ha| 2.0 * (w / ha).floor() + 1.0)
                .product::<f64>()
        };
        while cells(window) > MAX_WINDOW as f64 && window > h_max {
            window *= 0.8;
        }
        let Some(home) = super::interneuron::home(disc, space, state) else {
            return Ok(None);
        };
        let home = space.slot(home).expect("home is active");
        if self.stamp.len() != space.len() {
            self.stamp = vec![0; space.len()];
            self.index = vec![0; space.len()];
            self.tick = 0;
        }
        self.tick = self.tick.wrapping_add(1);
        if self.tick == 0 {
            self.stamp.fill(0);
            self.tick = 1;
        }
        let tick = self.tick;
        // the window: the slots joined to the home within the box
        let mut c = vec![0.0; n];
        let inside = |c: &[f64]| (0..n).all(|a| (c[a] - state[a]).abs() <= window);
        let mut nodes: Vec<u32> = vec![home as u32];
        self.stamp[home] = tick;
        let mut k = 0;
        while k < nodes.len() {
            let a = nodes[k] as usize;
            k += 1;
            for &b in space.neighbours(a) {
                let b = b as usize;
                if self.stamp[b] == tick {
                    continue;
                }
                disc.centre(space.neuron(b), &mut c);
                if inside(&c) {
                    self.stamp[b] = tick;
                    nodes.push(b as u32);
                }
            }
        }
        // holes, borders and the interior's local indices
        let mut depth = vec![0.0; nodes.len()];
        for (k, &a) in nodes.iter().enumerate() {
            disc.centre(space.neuron(a as usize), &mut c);
            depth[k] = holes.iter().map(|hl| hl.depth(&c)).fold(0.0, f64::max);
            self.index[a as usize] = k as u32;
        }
        if depth.iter().all(|d| *d == 0.0) {
            return Ok(None);
        }
        let in_window = |b: usize, stamp: &[u32]| stamp[b] == tick;
        const BORDER: u32 = u32::MAX;
        let mut local = vec![BORDER; nodes.len()];
        let mut interior: Vec<u32> = Vec::new();
        for (k, &a) in nodes.iter().enumerate() {
            if depth[k] > 0.0 {
                continue;
            }
            let whole = space
                .neighbours(a as usize)
                .iter()
                .all(|&b| in_window(b as usize, &self.stamp));
            if whole {
                local[k] = interior.len() as u32;
                interior.push(k as u32);
            }
        }
        let reuse = self.out_base.as_ref().is_some_and(|b| Arc::ptr_eq(b, base))
            && self.out.as_ref().is_some_and(|o| o.len() == base.len());
        if !reuse {
            self.out = Some(Arc::new(base.to_vec()));
            self.out_base = Some(base.clone());
            self.touched.clear();
        }
        let buf = self.out.as_mut().expect("made above");
        // a copy only while a reader still holds the last tick's field
        let out = Arc::make_mut(buf);
        for &a in &self.touched {
            out[a as usize] = base[a as usize];
        }
        self.touched.clear();
        self.touched.extend_from_slice(&nodes);
        if !interior.is_empty() {
            // (D' + λ − A') x = b_base + (the border's fixed activity), over the interior
            let (mut offsets, mut cols, mut diag, mut rhs) = (
                Vec::with_capacity(interior.len() + 1),
                Vec::new(),
                Vec::with_capacity(interior.len()),
                Vec::with_capacity(interior.len()),
            );
            offsets.push(0u32);
            for &k in &interior {
                let a = nodes[k as usize] as usize;
                let nb = space.neighbours(a);
                let mut row = (nb.len() as f64 + lambda) * base[a];
                let mut degree = 0.0;
                for &b in nb {
                    let b = b as usize;
                    row -= base[b];
                    let kb = self.index[b] as usize;
                    if depth[kb] > 0.0 {
                        continue; // a hole: a Neumann wall
                    }
                    degree += 1.0;
                    match local[kb] {
                        BORDER => row += base[b],
                        l => cols.push(l),
                    }
                }
                diag.push(degree);
                rhs.push(row);
                offsets.push(cols.len() as u32);
            }
            for w in offsets.windows(2) {
                cols[w[0] as usize..w[1] as usize].sort_unstable();
            }
            // without a leak, a pocket the holes close off has no fixed border: a leak far below
            // the equation's own keeps its system regular (the robot in it cannot get out anyway)
            let shift = if lambda > 0.0 { lambda } else { 1e-9 };
            let x = super::relax::solve_small(offsets, cols, diag, shift, &rhs)?;
            for (&k, v) in interior.iter().zip(x) {
                if v.is_finite() {
                    out[nodes[k as usize] as usize] = v;
                }
            }
        }
        // holes as hills above the window, higher towards the member
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for (k, &a) in nodes.iter().enumerate() {
            if depth[k] == 0.0 {
                lo = lo.min(out[a as usize]);
                hi = hi.max(out[a as usize]);
            }
        }
        if !hi.is_finite() {
            (lo, hi) = (0.0, 0.0);
        }
        let span = (hi - lo).max(hi.abs()).max(1e-300);
        for (k, &a) in nodes.iter().enumerate() {
            if depth[k] > 0.0 {
                out[a as usize] = hi + span * (1.0 + depth[k]);
            }
        }
        Ok(Some(buf.clone()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::grid::Lattice;
    use crate::model::interneuron::InterneuronOutputs;
    use crate::model::relax::screened::Screened;
    use std::sync::Mutex;

    /// A fleet of fixed others.
    struct Fixed(Mutex<Vec<Member>>);

    impl FleetView for Fixed {
        fn observe(&self, _: &[f64], near: Near<'_>) -> Seen {
            let others = self.0.lock().unwrap().clone();
            Seen {
                step: 0.0,
                others: others
                    .into_iter()
                    .filter(|m| near(0.0, &m.centre, m.radius, m.step))
                    .collect(),
            }
        }
    }

    fn open(k: usize) -> (Lattice, FreeSpace) {
        let l = Lattice::new(&[0.0, 0.0], &[k as f64, k as f64], &[k, k], false).unwrap();
        let f = FreeSpace::all(&l).unwrap();
        (l, f)
    }

    fn screened_field(l: &Lattice, f: &FreeSpace, target: &[f64]) -> (Arc<Vec<f64>>, usize, f64) {
        let sink = f.slot(l.nearest(target)).unwrap();
        let mut s = Screened::default();
        let mut sigma = Vec::new();
        s.solve(f, sink, &mut sigma).unwrap();
        (Arc::new(sigma), sink, s.lambda())
    }

    fn member(c: &[f64]) -> Member {
        Member {
            centre: c.to_vec(),
            radius: 1.5,
            step: 0.0,
        }
    }

    /// The step the descent reading takes from `q` on `sigma`.
    fn step(
        l: &Lattice,
        f: &FreeSpace,
        sigma: &[f64],
        q: &[f64],
        t: &[f64],
        sink: usize,
    ) -> Vec<f64> {
        let mut out = InterneuronOutputs::default();
        out.compute_descent(l, f, sigma, q, t, sink);
        assert!(!out.stalled, "stalled at {q:?}");
        out.planned.clone()
    }

    /// Asserts that every slot but the `skip`ped ones has a neighbour lower in `sigma`: the
    /// number checked.
    fn lower_neighbours(f: &FreeSpace, sigma: &[f64], skip: impl Fn(usize) -> bool) -> usize {
        let mut checked = 0;
        for a in (0..f.len()).filter(|&a| !skip(a)) {
            let lower = f
                .neighbours(a)
                .iter()
                .any(|&b| sigma[b as usize] < sigma[a]);
            assert!(lower, "slot {a} has no lower neighbour");
            checked += 1;
        }
        checked
    }

    #[test]
    fn a_member_in_the_way_is_walked_around_and_never_entered() {
        let (l, f) = open(32);
        let target = [28.5, 16.5];
        let (base, sink, lambda) = screened_field(&l, &f, &target);
        let other = [16.5, 16.5];
        let fleet = Arc::new(Fixed(Mutex::new(vec![member(&other)])));
        let mut ov = Overlay::new(fleet, 1.5);
        // without the overlay the robot drives straight through the member
        let mut q = vec![4.5, 16.5];
        let mut closest = f64::INFINITY;
        for _ in 0..400 {
            if dist(&q, &target) < 0.5 {
                break;
            }
            let sigma = ov.apply(&l, &f, &base, lambda, &q).unwrap();
            let sigma = sigma.as_deref().unwrap_or(&base);
            let sigma: &[f64] = sigma;
            let p = step(&l, &f, sigma, &q, &target, sink);
            let len = p.iter().map(|x| x * x).sum::<f64>().sqrt();
            let k = (0.3 / len).min(1.0);
            for a in 0..2 {
                q[a] += k * p[a];
            }
            closest = closest.min(dist(&q, &other));
        }
        assert!(dist(&q, &target) < 0.5, "did not arrive: {q:?}");
        assert!(closest >= 3.0, "came within {closest} of the member");
    }

    #[test]
    fn every_window_neuron_but_the_target_has_a_lower_neighbour() {
        let (l, f) = open(24);
        let target = [20.5, 12.5];
        let (base, sink, lambda) = screened_field(&l, &f, &target);
        let fleet = Arc::new(Fixed(Mutex::new(vec![
            member(&[12.5, 12.5]),
            member(&[13.5, 7.5]),
        ])));
        let mut ov = Overlay::new(fleet, 1.5);
        let sigma = ov
            .apply(&l, &f, &base, lambda, &[8.5, 11.5])
            .unwrap()
            .unwrap();
        assert_ne!(*sigma, *base);
        let hill = sigma.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        assert!(hill > 0.0, "holes are hills over the screened field (≤ 0)");
        lower_neighbours(&f, &sigma, |a| a == sink || sigma[a] > 0.0);
    }

    #[test]
    fn inside_a_member_the_robot_is_led_away_from_its_centre() {
        let (l, f) = open(24);
        let target = [20.5, 12.5];
        let (base, sink, lambda) = screened_field(&l, &f, &target);
        let other = [12.5, 12.5];
        let fleet = Arc::new(Fixed(Mutex::new(vec![member(&other)])));
        let mut ov = Overlay::new(fleet, 1.5);
        for q in [[11.5, 12.5], [13.2, 12.5], [12.5, 13.6], [11.8, 11.7]] {
            let sigma = ov.apply(&l, &f, &base, lambda, &q).unwrap().unwrap();
            let p = step(&l, &f, &sigma, &q, &target, sink);
            let away: f64 = (0..2).map(|a| p[a] * (q[a] - other[a])).sum();
            assert!(
                away > 0.0,
                "at {q:?} the step {p:?} is not away from {other:?}"
            );
        }
    }

    #[test]
    fn far_members_leave_the_field_as_it_is() {
        let (l, f) = open(32);
        let (base, _, lambda) = screened_field(&l, &f, &[28.5, 16.5]);
        let fleet = Arc::new(Fixed(Mutex::new(vec![member(&[28.5, 28.5])])));
        let mut ov = Overlay::new(fleet, 1.5);
        assert_eq!(ov.apply(&l, &f, &base, lambda, &[4.5, 4.5]).unwrap(), None);
    }

    #[test]
    fn the_window_keeps_the_fields_equation_off_the_holes() {
        let (l, f) = open(24);
        let (base, _, lambda) = screened_field(&l, &f, &[20.5, 12.5]);
        let other = [12.5, 12.5];
        let fleet = Arc::new(Fixed(Mutex::new(vec![member(&other)])));
        let mut ov = Overlay::new(fleet, 1.5);
        let q = [6.5, 12.5];
        let sigma = ov.apply(&l, &f, &base, lambda, &q).unwrap().unwrap();
        // the window's half width is 2 (1.5 + 1.5 + √2/2) + 2 ≈ 9.4: well inside it, every
        // neuron off the holes and their edges solves (L + λ) σ = the shared field's row
        let row = |s: &[f64], a: usize| {
            let nb = f.neighbours(a);
            (nb.len() as f64 + lambda) * s[a] - nb.iter().map(|&b| s[b as usize]).sum::<f64>()
        };
        let mut checked = 0;
        for a in 0..f.len() {
            let c = l.centre_vec(f.neuron(a));
            let deep = (0..2).all(|k| (c[k] - q[k]).abs() <= 8.0);
            let near_hole = std::iter::once(a as u32)
                .chain(f.neighbours(a).iter().copied())
                .any(|b| sigma[b as usize] > 0.0);
            if !deep || near_hole {
                continue;
            }
            let scale = 5.0 * sigma[a].abs();
            assert!(
                (row(&sigma, a) - row(&base, a)).abs() <= 1e-9 * scale,
                "slot {a}: {} against {}",
                row(&sigma, a),
                row(&base, a)
            );
            checked += 1;
        }
        assert!(checked > 150, "{checked} rows checked");
        // and the holes changed the field there
        assert!(sigma
            .iter()
            .zip(base.iter())
            .any(|(s, b)| s <= &0.0 && (s - b).abs() > 1e-3 * b.abs()));
    }

    #[test]
    fn a_kept_overlay_equals_a_fresh_one_state_after_state() {
        let (l, f) = open(32);
        let (base, _, lambda) = screened_field(&l, &f, &[28.5, 16.5]);
        let fleet = Arc::new(Fixed(Mutex::new(vec![member(&[16.5, 16.5])])));
        let mut kept = Overlay::new(fleet.clone(), 1.5);
        // the last tick's field held by a reader (as the interneuron layer may) on every other
        let mut held = None;
        let states = [
            [10.5, 16.5],
            [12.5, 14.5],
            [4.5, 4.5],
            [20.5, 18.5],
            [16.5, 21.0],
            [13.0, 16.0],
        ];
        for (k, q) in states.iter().enumerate() {
            let a = kept.apply(&l, &f, &base, lambda, q).unwrap();
            let b = Overlay::new(fleet.clone(), 1.5)
                .apply(&l, &f, &base, lambda, q)
                .unwrap();
            assert_eq!(a.as_deref(), b.as_deref(), "at {q:?}");
            if let Some(prev) = &held {
                let prev: &Arc<Vec<f64>> = prev;
                assert!(prev.iter().all(|v| v.is_finite()));
            }
            held = if k % 2 == 0 { a } else { None };
        }
    }

    #[test]
    fn the_uniform_source_descent_field_keeps_a_lower_neighbour_too() {
        // the descent field of the iterative solvers (no leak, a uniform source), with a pocket
        // the holes close off against the box's corner
        let (l, f) = open(24);
        let sink = f.slot(l.nearest(&[20.5, 12.5])).unwrap();
        let rhs = crate::model::discretizing::point_sink_rhs(&f, sink);
        let mut sigma = vec![0.0; f.len()];
        let opts = crate::model::relax::RelaxOptions {
            tolerance: 1e-12,
            ..Default::default()
        };
        crate::model::relax::solver_by_name("cg", &f, 2)
            .unwrap()
            .relax(&f, &rhs, &mut sigma, &opts)
            .unwrap();
        let base = Arc::new(sigma);
        let fleet = Arc::new(Fixed(Mutex::new(vec![
            member(&[12.5, 12.5]),
            member(&[4.5, 4.5]),
            member(&[0.5, 8.5]),
            member(&[8.5, 0.5]),
        ])));
        let mut ov = Overlay::new(fleet, 1.5);
        let sigma = ov.apply(&l, &f, &base, 0.0, &[8.5, 11.5]).unwrap().unwrap();
        assert!(sigma.iter().all(|v| v.is_finite()));
        let hill = |a: usize| sigma[a] > base.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let pocket = |a: usize| {
            let c = l.centre_vec(f.neuron(a));
            c[0] < 5.0 && c[1] < 5.0
        };
        let checked = lower_neighbours(&f, &sigma, |a| a == sink || hill(a) || pocket(a));
        assert!(checked > 400, "{checked}");
    }
}
