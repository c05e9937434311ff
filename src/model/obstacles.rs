//! Obstacles and the obstacle activity of discretizing neurons (Sec. 3.1).
//!
//! A neuron's *obstacle activity* is the fraction of its cell (the box of one spacing around its
//! centre) that obstacles cover. Neurons whose obstacle activity exceeds a threshold are inactive;
//! the default threshold 0 is the paper's "prudence": any neuron whose cell touches an obstacle is
//! inactive, so the cells of active neurons are wholly free.
//!
//! Occupancy grids are n-D arrays over the whole box (axis 0 fastest); reading them from map files
//! (Moving AI, ROS map_server) is [`crate::formats::maps`]'s business.

use super::error::{check_vector, ModelError};
pub use super::freespace::Layout;
use super::grid::Discretization;

/// Half-width, in spacings, of the box about a partly covered neuron's centre and of the tube
/// about a connection's centre line that [`Coverage::Connected`] needs clear: twice the distance
/// off a centre line at which the descent reading lets a plant set out along it, so a plant
/// steered along the line never comes nearer an obstacle than an eighth of a spacing.
pub const TUBE: f64 = 0.125;

/// How a lattice's neurons cover the obstacles of a world.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Coverage {
    /// The paper's prudence: a neuron whose cell an obstacle touches is silent, so the cells of
    /// active neurons are wholly free (the blob readings of the dipole and target fields need
    /// it).
    #[default]
    Prudent,
    /// A partly covered neuron stays active where its centre is clear and is silent only where
    /// every step from it would cut through an obstacle; a connection along which a step would
    /// is cut. Narrow passages between obstacles stay open when the lattice resolves them; the
    /// descent reading steers through partly covered cells along their centre lines.
    Connected,
}

/// An n-D occupancy array over the whole box: one flag per cell, axis 0 varying fastest.
#[derive(Debug, Clone, PartialEq)]
pub struct OccupancyGrid {
    shape: Vec<usize>,
    occupied: Vec<bool>,
    /// Prefix counts over a grid one larger along each axis: entry `i` counts the occupied cells
    /// with every coordinate below `i`'s, so the covered volume of any box costs `4^n` lookups
    /// however many cells it spans ([`OccupancyGrid::covered`]).
    prefix: Vec<u32>,
}

impl OccupancyGrid {
    /// A grid of `shape` cells with `occupied[i]` nonzero for obstacle cells.
    pub fn new(shape: Vec<usize>, occupied: Vec<bool>) -> Result<Self, ModelError> {
        let bad = |why: String| ModelError::Map {
            source_name: "occupancy".into(),
            why,
        };
        if shape.is_empty() || shape.contains(&0) {
            return Err(bad(format!("shape {shape:?} has an empty axis")));
        }
        let len = shape
            .iter()
            .try_fold(1usize, |a, &k| a.checked_mul(k))
            .ok_or_else(|| bad(format!("shape {shape:?} overflows")))?;
        if len != occupied.len() {
            return Err(bad(format!(
                "shape {shape:?} needs {len} cells, {} given",
                occupied.len()
            )));
        }
        if shape.len() > 16 {
            return Err(bad(format!("shape {shape:?} has more than 16 axes")));
        }
        let prefix = prefix_counts(&shape, &occupied)
            .ok_or_else(|| bad(format!("shape {shape:?} has too many cells to count")))?;
        Ok(OccupancyGrid {
            shape,
            occupied,
            prefix,
        })
    }

    /// Bytes a grid of `cells` cells with `axes` axes holds (flags and prefix counts).
    pub fn bytes_for(shape: &[usize]) -> u64 {
        let cells = shape.iter().fold(1u64, |a, &k| a.saturating_mul(k as u64));
        let ext = shape
            .iter()
            .fold(1u64, |a, &k| a.saturating_mul(k as u64 + 1));
        cells.saturating_add(ext.saturating_mul(4))
    }

    /// The occupied volume, in cells, of the box `t0..t1` in grid coordinates (cell `k` spans
    /// `k..k+1` along each axis; parts outside the grid count as free): `0` exactly when no
    /// occupied cell overlaps the box by more than a rounding sliver. The cost is the lesser of
    /// the cells the box spans and `4^n` (prefix counts, inclusion–exclusion of the piecewise
    /// multilinear occupied volume), so it does not grow with the box.
    pub fn covered(&self, t0: &[f64], t1: &[f64]) -> f64 {
        let Some(span) = self.span(t0, t1) else {
            return 0.0;
        };
        let n = self.shape.len();
        if span.cells <= 1u64 << (2 * n.min(31)) {
            self.covered_cell_by_cell(&span)
        } else {
            self.covered_by_prefix(&span)
        }
    }

    /// The box `t0..t1` clamped to the grid, its ends within a rounding sliver of a cell face
    /// snapped to it; `None` when nothing of it is left.
    fn span(&self, t0: &[f64], t1: &[f64]) -> Option<Span> {
        let n = self.shape.len();
        let mut s = Span {
            t0: [0.0; 16],
            t1: [0.0; 16],
            lo: [0; 16],
            hi: [0; 16],
            cells: 1,
        };
        for a in 0..n {
            let k = self.shape[a] as f64;
            let snap = |t: f64| {
                let t = t.clamp(0.0, k);
                if (t - t.round()).abs() < 1e-9 {
                    t.round()
                } else {
                    t
                }
            };
            (s.t0[a], s.t1[a]) = (snap(t0[a]), snap(t1[a]));
            if s.t1[a] <= s.t0[a] {
                return None;
            }
            s.lo[a] = (s.t0[a].floor() as usize).min(self.shape[a] - 1);
            s.hi[a] =
                ((s.t1[a].ceil() as usize).saturating_sub(1)).clamp(s.lo[a], self.shape[a] - 1);
            s.cells = s.cells.saturating_mul((s.hi[a] - s.lo[a] + 1) as u64);
        }
        Some(s)
    }

    /// [`OccupancyGrid::covered`] by the prefix counts.
    fn covered_by_prefix(&self, span: &Span) -> f64 {
        let n = self.shape.len();
        let (a0, a1) = (&span.t0, &span.t1);
        // the whole cells the box touches: none occupied is exactly zero, all is the volume
        let count = self.count_in(&span.lo[..n], &span.hi[..n]);
        if count == 0 {
            return 0.0;
        }
        if count == span.cells {
            return (0..n).map(|a| a1[a] - a0[a]).product();
        }
        // V(t) = prefix-count volume of 0..t is multilinear within each cell, so V at a point is
        // the interpolation of the prefix counts at its cell's corners; the box's volume is
        // inclusion–exclusion of V over its corners: per axis up to four (index, weight) terms
        let mut terms = [[(0usize, 0.0f64); 4]; 16];
        let mut counts = [0usize; 16];
        for a in 0..n {
            let mut m = 0;
            for (t, sign) in [(a1[a], 1.0), (a0[a], -1.0)] {
                let i = (t.floor() as usize).min(self.shape[a] - 1);
                let f = t - i as f64;
                for (idx, w) in [(i, 1.0 - f), (i + 1, f)] {
                    if w != 0.0 {
                        terms[a][m] = (idx, sign * w);
                        m += 1;
                    }
                }
            }
            counts[a] = m;
        }
        let mut strides = [0usize; 16];
        let mut stride = 1;
        for a in 0..n {
            strides[a] = stride;
            stride *= self.shape[a] + 1;
        }
        let mut pick = [0usize; 16];
        let mut total = 0.0;
        loop {
            let (mut idx, mut w) = (0, 1.0);
            for a in 0..n {
                let (i, wa) = terms[a][pick[a]];
                idx += i * strides[a];
                w *= wa;
            }
            total += w * f64::from(self.prefix[idx]);
            let mut a = 0;
            loop {
                if a == n {
                    return total.max(0.0);
                }
                pick[a] += 1;
                if pick[a] < counts[a] {
                    break;
                }
                pick[a] = 0;
                a += 1;
            }
        }
    }

    /// Occupied cells with index in `lo..=hi` along every axis (inclusion–exclusion of the
    /// prefix counts, exact).
    fn count_in(&self, lo: &[usize], hi: &[usize]) -> u64 {
        let n = lo.len();
        let mut total: i64 = 0;
        for corner in 0..1usize << n {
            let (mut idx, mut stride, mut neg) = (0, 1, false);
            for a in 0..n {
                let upper = corner >> a & 1 == 1;
                idx += stride * if upper { hi[a] + 1 } else { lo[a] };
                neg ^= !upper;
                stride *= self.shape[a] + 1;
            }
            let v = i64::from(self.prefix[idx]);
            total += if neg { -v } else { v };
        }
        total.max(0) as u64
    }

    /// [`OccupancyGrid::covered`] by visiting every cell of `lo..=hi` (the cheaper way for a
    /// box spanning few cells).
    fn covered_cell_by_cell(&self, span: &Span) -> f64 {
        let n = self.shape.len();
        let (t0, t1, lo, hi) = (&span.t0, &span.t1, &span.lo, &span.hi);
        let mut k = [0usize; 16];
        k[..n].copy_from_slice(&lo[..n]);
        let mut total = 0.0;
        loop {
            if self.flag(&k[..n]) {
                let mut f = 1.0;
                for a in 0..n {
                    let l = t0[a].max(k[a] as f64);
                    let u = t1[a].min(k[a] as f64 + 1.0);
                    f *= (u - l).max(0.0);
                }
                total += f;
            }
            let mut a = 0;
            loop {
                if a == n {
                    return total;
                }
                if k[a] < hi[a] {
                    k[a] += 1;
                    break;
                }
                k[a] = lo[a];
                a += 1;
            }
        }
    }

    /// From bytes, nonzero = obstacle (the gRPC `OccupancyGrid` layout).
    pub fn from_bytes(shape: Vec<usize>, bytes: &[u8]) -> Result<Self, ModelError> {
        OccupancyGrid::new(shape, bytes.iter().map(|b| *b != 0).collect())
    }

    /// Cells per axis.
    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    /// Occupancy flags, axis 0 fastest.
    pub fn occupied(&self) -> &[bool] {
        &self.occupied
    }

    /// Number of occupied cells.
    pub fn count_occupied(&self) -> usize {
        self.occupied.iter().filter(|o| **o).count()
    }

    fn flag(&self, coords: &[usize]) -> bool {
        let mut i = 0;
        let mut stride = 1;
        for (c, k) in coords.iter().zip(&self.shape) {
            i += c * stride;
            stride *= k;
        }
        self.occupied[i]
    }
}

/// A box in grid coordinates, clamped and snapped ([`OccupancyGrid::covered`]): its ends, the
/// index range of the cells it touches per axis, and their number.
struct Span {
    t0: [f64; 16],
    t1: [f64; 16],
    lo: [usize; 16],
    hi: [usize; 16],
    cells: u64,
}

/// One obstacle in state space.
#[derive(Debug, Clone, PartialEq)]
pub enum Obstacle {
    /// An axis-aligned box `lower..upper`.
    Box {
        /// Lower corner.
        lower: Vec<f64>,
        /// Upper corner.
        upper: Vec<f64>,
    },
    /// A ball.
    Ball {
        /// Centre.
        center: Vec<f64>,
        /// Radius.
        radius: f64,
    },
    /// An occupancy grid covering the whole box of the discretization.
    Grid(OccupancyGrid),
}

impl Obstacle {
    /// The axis-aligned box `lower..upper`.
    pub fn cuboid(lower: &[f64], upper: &[f64]) -> Obstacle {
        Obstacle::Box {
            lower: lower.to_vec(),
            upper: upper.to_vec(),
        }
    }

    /// The ball of `radius` about `center`.
    pub fn ball(center: &[f64], radius: f64) -> Obstacle {
        Obstacle::Ball {
            center: center.to_vec(),
            radius,
        }
    }

    /// Checks the obstacle's numbers against dimension `n`.
    pub fn validate(&self, n: usize) -> Result<(), ModelError> {
        match self {
            Obstacle::Box { lower, upper } => {
                check_vector("obstacle box lower", lower, n)?;
                check_vector("obstacle box upper", upper, n)?;
                if lower.iter().zip(upper).any(|(l, u)| u < l) {
                    return Err(ModelError::invalid(
                        "obstacle box",
                        format!("upper {upper:?} is below lower {lower:?}"),
                    ));
                }
            }
            Obstacle::Ball { center, radius } => {
                check_vector("obstacle ball center", center, n)?;
                if !radius.is_finite() || *radius < 0.0 {
                    return Err(ModelError::invalid(
                        "obstacle ball radius",
                        format!("{radius} is not a non-negative number"),
                    ));
                }
            }
            Obstacle::Grid(g) => {
                if g.shape.len() != n {
                    return Err(ModelError::Dimension {
                        what: "occupancy shape".into(),
                        expected: n,
                        got: g.shape.len(),
                    });
                }
            }
        }
        Ok(())
    }
}

/// The obstacles of a world, over the box `lower..upper`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Obstacles {
    lower: Vec<f64>,
    upper: Vec<f64>,
    items: Vec<Obstacle>,
}

impl Obstacles {
    /// Validated obstacles over the box.
    pub fn new(lower: &[f64], upper: &[f64], items: Vec<Obstacle>) -> Result<Self, ModelError> {
        let n = lower.len();
        check_vector("upper", upper, n)?;
        for o in &items {
            o.validate(n)?;
        }
        Ok(Obstacles {
            lower: lower.to_vec(),
            upper: upper.to_vec(),
            items,
        })
    }

    /// No obstacles.
    pub fn none(disc: &dyn Discretization) -> Self {
        Obstacles {
            lower: disc.lower().to_vec(),
            upper: disc.upper().to_vec(),
            items: vec![],
        }
    }

    /// The obstacles.
    pub fn items(&self) -> &[Obstacle] {
        &self.items
    }

    /// The box's lower corner.
    pub fn lower(&self) -> &[f64] {
        &self.lower
    }

    /// The box's upper corner.
    pub fn upper(&self) -> &[f64] {
        &self.upper
    }

    /// True when `q` lies inside an obstacle (the exact geometry, used for collision checks).
    pub fn contains(&self, q: &[f64]) -> bool {
        self.items.iter().any(|o| match o {
            Obstacle::Box { lower, upper } => q
                .iter()
                .zip(lower.iter().zip(upper))
                .all(|(x, (l, u))| *x > *l && *x < *u),
            Obstacle::Ball { center, radius } => {
                q.iter()
                    .zip(center)
                    .map(|(a, b)| (a - b).powi(2))
                    .sum::<f64>()
                    < radius * radius
            }
            Obstacle::Grid(g) => {
                let mut c = [0usize; 16];
                for a in 0..q.len() {
                    let t = (q[a] - self.lower[a]) / (self.upper[a] - self.lower[a])
                        * g.shape[a] as f64;
                    c[a] = (t.floor().max(0.0) as usize).min(g.shape[a] - 1);
                }
                g.flag(&c[..q.len()])
            }
        })
    }

    /// Obstacle activity of each neuron: the largest fraction of its window covered by one obstacle
    /// (for a grid: by its occupied cells together). The window is the neuron's cell widened by
    /// `margin` spacings on every side: with a margin, neurons near an obstacle fall silent too,
    /// which keeps the plant that far from it (the paper's "prudence").
    pub fn activity(&self, disc: &dyn Discretization, margin: f64) -> Vec<f64> {
        let widen: Vec<f64> = disc.spacing().iter().map(|h| h * margin.max(0.0)).collect();
        self.activity_widened(disc, &widen)
    }

    /// Obstacle activity of each neuron over its cell widened by `widen[a]` (state units) on both
    /// sides along axis a.
    pub fn activity_widened(&self, disc: &dyn Discretization, widen: &[f64]) -> Vec<f64> {
        self.activity_stoppable(disc, widen, &never)
            .expect("never stopped")
    }

    /// [`Obstacles::activity_widened`], asking `stop` every [`STOP_EVERY`] neurons and ending with
    /// [`ModelError::Cancelled`] once it says so.
    fn activity_stoppable(
        &self,
        disc: &dyn Discretization,
        widen: &[f64],
        stop: &dyn Fn() -> bool,
    ) -> Result<Vec<f64>, ModelError> {
        let n = disc.dim();
        let h: Vec<f64> = disc
            .spacing()
            .iter()
            .zip(widen)
            .map(|(x, w)| x + 2.0 * w.max(0.0))
            .collect();
        let h = h.as_slice();
        let mut c = vec![0.0; n];
        (0..disc.len())
            .map(|i| {
                stop_at(i, stop)?;
                disc.centre(i, &mut c);
                Ok(self
                    .items
                    .iter()
                    .map(|o| self.coverage(o, &c, h))
                    .fold(0.0, f64::max))
            })
            .collect()
    }

    /// The active (free-space) mask: obstacle activity (with `margin`) not above `threshold`.
    pub fn active_mask(&self, disc: &dyn Discretization, threshold: f64, margin: f64) -> Vec<bool> {
        self.activity(disc, margin)
            .iter()
            .map(|a| *a <= threshold)
            .collect()
    }

    /// The active mask with a clearance (`widen[a]` state units along axis a) that never changes
    /// the connectivity of free space, with the prudent coverage: see [`Obstacles::layout`].
    pub fn clearance_mask(
        &self,
        disc: &dyn Discretization,
        threshold: f64,
        widen: &[f64],
    ) -> Vec<bool> {
        self.layout(disc, threshold, widen, Coverage::Prudent).mask
    }

    /// How the neurons of `disc` cover these obstacles, with a clearance (`widen[a]` state units
    /// along axis a) that never changes the connectivity of free space.
    ///
    /// A neuron is *free* when its own cell's obstacle activity is not above `threshold`. With
    /// [`Coverage::Connected`] a neuron whose cell is partly covered is free too when a box of
    /// [`TUBE`] spacings about its centre is clear; its connection to a neighbour is cut when the
    /// tube of [`TUBE`] spacings about the segment between their centres is not, and it is silent
    /// when every connection is cut. Other neurons are silent.
    ///
    /// A free neuron whose cell widened by `clearance` on every side is above the threshold lies
    /// in the *clearance band*; band neurons fall silent one at a time, nearest the obstacles
    /// first, but only while the silencing keeps free space as connected as it was: a band neuron
    /// stays active when it has no active neighbour, when its active neighbours are not connected
    /// to each other through active neurons next to it, or when a silent band neighbour would lose
    /// its last active neighbour. So a corridor narrower than twice the clearance keeps a line of
    /// active neurons (the ones farthest from its walls), every free neuron keeps an active
    /// neighbour or stays active itself, and two free cells connected in the map stay connected
    /// through active neurons; only wide passages get the full clearance.
    pub fn layout(
        &self,
        disc: &dyn Discretization,
        threshold: f64,
        widen: &[f64],
        coverage: Coverage,
    ) -> Layout {
        self.layout_stoppable(disc, threshold, widen, coverage, &never)
            .expect("never stopped")
    }

    /// [`Obstacles::layout`], asking `stop` every [`STOP_EVERY`] neurons of each of its passes
    /// and ending with [`ModelError::Cancelled`] once it says so (a world build whose client has
    /// gone).
    pub fn layout_stoppable(
        &self,
        disc: &dyn Discretization,
        threshold: f64,
        widen: &[f64],
        coverage: Coverage,
        stop: &dyn Fn() -> bool,
    ) -> Result<Layout, ModelError> {
        let zero = vec![0.0; disc.dim()];
        let activity = self.activity_stoppable(disc, &zero, stop)?;
        let mut layout = Layout::plain(activity.iter().map(|a| *a <= threshold).collect());
        if coverage == Coverage::Connected && !self.items.is_empty() {
            self.keep_partly_covered(disc, &activity, threshold, &mut layout, stop)?;
        }
        if widen.iter().all(|w| *w <= 0.0) || self.items.is_empty() {
            return Ok(layout);
        }
        let free = layout.mask.clone();
        let soft = self.activity_stoppable(disc, widen, stop)?;
        // the band, most covered (nearest the obstacles) first
        let mut band: Vec<usize> = (0..disc.len())
            .filter(|&i| free[i] && soft[i] > threshold)
            .collect();
        band.sort_by(|&a, &b| soft[b].total_cmp(&soft[a]).then(a.cmp(&b)));
        for (k, i) in band.into_iter().enumerate() {
            stop_at(k, stop)?;
            if silencing_keeps_connectivity(disc, &free, &layout, i) {
                layout.mask[i] = false;
            }
        }
        Ok(layout)
    }

    /// [`Coverage::Connected`]: activates the partly covered neurons whose centre is clear and
    /// cuts their connections whose tube is not.
    fn keep_partly_covered(
        &self,
        disc: &dyn Discretization,
        activity: &[f64],
        threshold: f64,
        layout: &mut Layout,
        stop: &dyn Fn() -> bool,
    ) -> Result<(), ModelError> {
        let n = disc.dim();
        let h = disc.spacing().to_vec();
        let tube: Vec<f64> = h.iter().map(|x| 2.0 * TUBE * x).collect();
        let mut c = vec![0.0; n];
        let mut partial = vec![false; disc.len()];
        for i in 0..disc.len() {
            stop_at(i, stop)?;
            if activity[i] > threshold && activity[i] < 1.0 {
                disc.centre(i, &mut c);
                partial[i] = self.clear(&c, &tube);
            }
        }
        if !partial.iter().any(|p| *p) {
            return Ok(());
        }
        let mut cut = Vec::new();
        let (mut cj, mut mid, mut size) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
        for i in 0..disc.len() {
            stop_at(i, stop)?;
            if !partial[i] {
                continue;
            }
            disc.centre(i, &mut c);
            let mut linked = 0;
            disc.for_each_neighbour(i, &mut |j| {
                if !(layout.mask[j] || partial[j]) {
                    return;
                }
                disc.centre(j, &mut cj);
                for a in 0..n {
                    mid[a] = 0.5 * (c[a] + cj[a]);
                    size[a] = (cj[a] - c[a]).abs() + tube[a];
                }
                if self.clear(&mid, &size) {
                    linked += 1;
                } else if i < j || !partial[j] {
                    cut.push((i.min(j) as u32, i.max(j) as u32));
                }
            });
            // a neuron every step from which would cut an obstacle is no help to anyone
            partial[i] = linked > 0;
        }
        cut.sort_unstable();
        cut.dedup();
        for (i, p) in partial.iter().enumerate() {
            layout.mask[i] |= *p;
        }
        layout.partial = partial;
        layout.cut = cut;
        Ok(())
    }

    /// True when no obstacle overlaps the box of widths `size` about `c`.
    fn clear(&self, c: &[f64], size: &[f64]) -> bool {
        self.items.iter().all(|o| self.coverage(o, c, size) == 0.0)
    }

    fn coverage(&self, o: &Obstacle, c: &[f64], h: &[f64]) -> f64 {
        match o {
            Obstacle::Box { lower, upper } => (0..c.len())
                .map(|a| {
                    let lo = (c[a] - h[a] / 2.0).max(lower[a]);
                    let hi = (c[a] + h[a] / 2.0).min(upper[a]);
                    let part = (hi - lo) / h[a];
                    if part > 1e-9 {
                        part
                    } else {
                        0.0
                    }
                })
                .product(),
            Obstacle::Ball { center, radius } => {
                // Signed distance from the cell centre to the sphere, in units of the cell's
                // half-diagonal: an estimate that is 0 exactly when the cell cannot touch the ball.
                let half_diag = h.iter().map(|x| (x / 2.0).powi(2)).sum::<f64>().sqrt();
                // nearest point of the cell to the centre decides whether they touch
                let near2: f64 = (0..c.len())
                    .map(|a| {
                        let d = (center[a] - c[a]).abs() - h[a] / 2.0;
                        d.max(0.0).powi(2)
                    })
                    .sum();
                if near2 >= radius * radius {
                    return 0.0;
                }
                let d = super::grid::dist(c, center);
                ((radius - d) / (2.0 * half_diag) + 0.5).clamp(1e-6, 1.0)
            }
            Obstacle::Grid(g) => {
                let n = c.len();
                let mut t0 = [0.0f64; 16];
                let mut t1 = [0.0f64; 16];
                let mut scale = 1.0;
                for a in 0..n {
                    let gh = (self.upper[a] - self.lower[a]) / g.shape[a] as f64;
                    t0[a] = (c[a] - h[a] / 2.0 - self.lower[a]) / gh;
                    t1[a] = (c[a] + h[a] / 2.0 - self.lower[a]) / gh;
                    scale *= gh / h[a];
                }
                // the covered volume in cells, as a fraction of the window's
                let f = g.covered(&t0[..n], &t1[..n]) * scale;
                if f > 1e-9 {
                    f.min(1.0)
                } else {
                    0.0
                }
            }
        }
    }
}

/// The prefix counts of [`OccupancyGrid`]: `None` when they do not fit in `u32`.
fn prefix_counts(shape: &[usize], occupied: &[bool]) -> Option<Vec<u32>> {
    if occupied.len() >= u32::MAX as usize {
        return None;
    }
    let ext: Vec<usize> = shape.iter().map(|k| k + 1).collect();
    let len = ext.iter().try_fold(1usize, |a, &k| a.checked_mul(k))?;
    let mut p = Vec::new();
    p.try_reserve_exact(len).ok()?;
    p.resize(len, 0u32);
    // each occupied cell at its index shifted by one along every axis
    let n = shape.len();
    let mut k = vec![0usize; n];
    for &o in occupied {
        if o {
            let (mut idx, mut stride) = (0, 1);
            for a in 0..n {
                idx += (k[a] + 1) * stride;
                stride *= ext[a];
            }
            p[idx] = 1;
        }
        for a in 0..n {
            k[a] += 1;
            if k[a] < shape[a] {
                break;
            }
            k[a] = 0;
        }
    }
    // running sums along each axis in turn
    let mut stride = 1;
    for a in 0..n {
        for i in 0..len {
            if (i / stride) % ext[a] != 0 {
                p[i] += p[i - stride];
            }
        }
        stride *= ext[a];
    }
    Some(p)
}

/// True when neuron `i` (active in `layout`) can fall silent without changing how free space is
/// connected (see [`Obstacles::layout`]); `free` marks the neurons active before the clearance.
/// A pass over the neurons asks whether its work is still wanted once every this many neurons:
/// with the obstacle tests a request may ask for per neuron, well under 100 ms of work.
pub const STOP_EVERY: usize = 256;

fn never() -> bool {
    false
}

/// `Err(Cancelled)` when the `i`-th step of a pass is a multiple of [`STOP_EVERY`] and `stop()`.
fn stop_at(i: usize, stop: &dyn Fn() -> bool) -> Result<(), ModelError> {
    if i % STOP_EVERY == 0 && stop() {
        return Err(ModelError::Cancelled("obstacle layout".into()));
    }
    Ok(())
}

fn silencing_keeps_connectivity(
    disc: &dyn Discretization,
    free: &[bool],
    layout: &Layout,
    i: usize,
) -> bool {
    let mask = &layout.mask;
    let mut nbrs = Vec::new();
    let mut silent_free = Vec::new();
    disc.for_each_neighbour(i, &mut |j| {
        if !layout.linked(i, j) {
            return;
        }
        if mask[j] {
            nbrs.push(j);
        } else if free[j] {
            silent_free.push(j);
        }
    });
    if nbrs.is_empty() {
        return false; // an isolated pocket of free space keeps its neuron
    }
    // a silent free neighbour must keep an active neighbour besides i
    for &k in &silent_free {
        let mut other = false;
        disc.for_each_neighbour(k, &mut |j| {
            other |= j != i && mask[j] && layout.linked(k, j)
        });
        if !other {
            return false;
        }
    }
    // the active neighbours must stay connected through active neurons next to i (within one
    // spacing of it along every axis)
    let n = disc.dim();
    let ci = disc.centre_vec(i);
    let h = disc.spacing().to_vec();
    let mut c = vec![0.0; n];
    let mut near = |j: usize| {
        disc.centre(j, &mut c);
        (0..n).all(|a| (c[a] - ci[a]).abs() <= h[a] * (1.0 + 1e-9))
    };
    let mut seen = vec![nbrs[0]];
    let mut stack = vec![nbrs[0]];
    while let Some(v) = stack.pop() {
        let mut next = Vec::new();
        disc.for_each_neighbour(v, &mut |j| {
            if j != i && mask[j] && layout.linked(v, j) && !seen.contains(&j) {
                next.push(j);
            }
        });
        for j in next {
            if near(j) {
                seen.push(j);
                stack.push(j);
            }
        }
    }
    nbrs.iter().all(|j| seen.contains(j))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::grid::Lattice;

    #[test]
    fn a_clearance_silences_the_band_but_keeps_every_passage_and_dead_end() {
        // 9 x 5 map: a wall at x = 4 with a door one cell wide at y = 2, a dead end in the wall
        let rows = [
            "....#....",
            "....#....",
            ".........",
            "....#....",
            "....#....",
        ];
        let occupied: Vec<bool> = rows
            .iter()
            .flat_map(|r| r.bytes().map(|b| b == b'#'))
            .collect();
        let g = OccupancyGrid::new(vec![9, 5], occupied).unwrap();
        let l = Lattice::new(&[0.0, 0.0], &[9.0, 5.0], &[9, 5], false).unwrap();
        let obs = Obstacles::new(l.lower(), l.upper(), vec![Obstacle::Grid(g)]).unwrap();
        let hard = obs.clearance_mask(&l, 0.0, &[0.0, 0.0]);
        assert_eq!(hard.iter().filter(|m| !**m).count(), 4);
        let clear = obs.clearance_mask(&l, 0.0, &[1.0, 1.0]);
        // the door and the cells before it stay: the two rooms stay connected
        let f = crate::model::freespace::FreeSpace::new(&l, &clear).unwrap();
        assert_eq!(f.component_count(), 1);
        assert!(clear[l.index(&[4, 2])]);
        // cells next to the wall far from the door fall silent; cells two away do not
        assert!(!clear[l.index(&[3, 0])] && !clear[l.index(&[5, 4])]);
        assert!(clear[l.index(&[1, 0])] && clear[l.index(&[7, 4])]);
        // every silent free cell keeps an active neighbour (a plant can start there)
        for i in 0..l.len() {
            if hard[i] && !clear[i] {
                let mut active = false;
                l.for_each_neighbour(i, &mut |j| active |= clear[j]);
                assert!(active, "neuron {i}");
            }
        }
    }

    #[test]
    fn connected_coverage_keeps_a_passage_one_spacing_wide_and_cuts_only_unsafe_steps() {
        use crate::model::freespace::FreeSpace;
        // 10 × 10 over the unit square; a wall at x ∈ [0.42, 0.58] with a gap y ∈ [0.43, 0.53]
        // (one spacing, off the lattice lines): the column of centres x = 0.45, 0.55 lies in
        // the wall, the row y = 0.45 in the gap, 0.02 from its lower side
        let l = Lattice::unit(2, 10).unwrap();
        let obs = Obstacles::new(
            l.lower(),
            l.upper(),
            vec![
                Obstacle::cuboid(&[0.42, 0.0], &[0.58, 0.43]),
                Obstacle::cuboid(&[0.42, 0.53], &[0.58, 1.0]),
            ],
        )
        .unwrap();
        let prudent = obs.layout(&l, 0.0, &[0.0, 0.0], Coverage::Prudent);
        let f = FreeSpace::with_layout(&l, &prudent).unwrap();
        assert_eq!(
            f.component_count(),
            2,
            "the prudent coverage closes the gap"
        );
        for clearance in [0.0, 0.05, 0.1, 0.3] {
            let layout = obs.layout(&l, 0.0, &[clearance; 2], Coverage::Connected);
            let f = FreeSpace::with_layout(&l, &layout).unwrap();
            assert_eq!(f.component_count(), 1, "clearance {clearance}");
            // the gap's neurons are partly covered and active
            for x in [4, 5] {
                let i = l.index(&[x, 4]);
                assert!(layout.mask[i] && layout.is_partial(i), "({x}, 4)");
            }
        }
        let layout = obs.layout(&l, 0.0, &[0.0, 0.0], Coverage::Connected);
        // a step from the gap up or down would cross the wall: cut; along the gap: kept
        let (a, up, east) = (l.index(&[4, 4]), l.index(&[4, 5]), l.index(&[5, 4]));
        assert!(!layout.mask[up] || !layout.linked(a, up));
        assert!(layout.linked(a, east));
        // every kept connection's tube misses the obstacles (checked here with the exact
        // segment between the centres, which the tube contains)
        let f = FreeSpace::with_layout(&l, &layout).unwrap();
        for s in 0..f.len() {
            for &t in f.neighbours(s) {
                let (p, q) = (
                    l.centre_vec(f.neuron(s)),
                    l.centre_vec(f.neuron(t as usize)),
                );
                for k in 0..=20 {
                    let x: Vec<f64> = (0..2)
                        .map(|d| p[d] + (q[d] - p[d]) * k as f64 / 20.0)
                        .collect();
                    assert!(!obs.contains(&x), "{p:?} -> {q:?}");
                }
            }
        }
    }

    #[test]
    fn box_and_ball_activity() {
        let l = Lattice::unit(2, 10).unwrap();
        let obs = Obstacles::new(
            l.lower(),
            l.upper(),
            vec![
                Obstacle::cuboid(&[0.4, 0.4], &[0.6, 0.6]),
                Obstacle::ball(&[0.15, 0.85], 0.01),
            ],
        )
        .unwrap();
        let m = obs.active_mask(&l, 0.0, 0.0);
        assert_eq!(m.iter().filter(|a| !**a).count(), 5);
        assert!(!m[l.nearest(&[0.45, 0.45])]);
        assert!(!m[l.nearest(&[0.15, 0.85])]);
        assert!(obs.contains(&[0.5, 0.5]) && !obs.contains(&[0.3, 0.5]));
        assert!(Obstacles::new(
            l.lower(),
            l.upper(),
            vec![Obstacle::ball(&[0.0, 0.0], f64::NAN)]
        )
        .is_err());
    }
}

#[cfg(test)]
mod grid_coverage {
    use super::*;
    use crate::model::rng::Rng;

    fn random_grid(rng: &mut Rng, shape: Vec<usize>, p: f64) -> OccupancyGrid {
        let len = shape.iter().product();
        let occ = (0..len).map(|_| rng.uniform() < p).collect();
        OccupancyGrid::new(shape, occ).unwrap()
    }

    /// The prefix counts give the covered volume the cell-by-cell sum gives, for boxes of any
    /// size, position and overhang, on random grids in 1 to 4 dimensions (both ways are
    /// called; `covered` alone picks one).
    #[test]
    fn prefix_counts_and_the_cell_by_cell_sum_agree() {
        let mut rng = Rng::new(17);
        for case in 0..400 {
            let n = 1 + case % 4;
            let shape: Vec<usize> = (0..n).map(|_| 1 + rng.below(9)).collect();
            let g = random_grid(&mut rng, shape.clone(), [0.0, 0.3, 0.9, 1.0][case % 4]);
            let mut t0 = vec![0.0; n];
            let mut t1 = vec![0.0; n];
            for a in 0..n {
                let k = shape[a] as f64;
                // some ends on cell faces, some a rounding sliver off one, some outside
                let end = |rng: &mut Rng| match rng.below(4) {
                    0 => rng.below(shape[a] + 1) as f64,
                    1 => rng.below(shape[a] + 1) as f64 + 1e-12,
                    _ => rng.uniform() * (k + 2.0) - 1.0,
                };
                let (x, y) = (end(&mut rng), end(&mut rng));
                (t0[a], t1[a]) = (x.min(y), x.max(y) + 1e-3);
            }
            let fast = prefix_volume(&g, &t0, &t1);
            let slow = slow_volume(&g, &t0, &t1);
            assert!(
                (fast - slow).abs() <= 1e-9 * (1.0 + slow),
                "{shape:?} {t0:?}..{t1:?}: prefix {fast} cell by cell {slow}"
            );
            let picked = g.covered(&t0, &t1);
            assert!((picked - slow).abs() <= 1e-9 * (1.0 + slow));
            assert_eq!(
                picked == 0.0,
                slow <= 1e-9,
                "zero exactly when nothing overlaps"
            );
        }
    }

    /// A grid-independent reference: the overlap of the box with every occupied cell.
    fn slow_volume(g: &OccupancyGrid, t0: &[f64], t1: &[f64]) -> f64 {
        let n = g.shape().len();
        let mut total = 0.0;
        let mut k = vec![0usize; n];
        for &o in g.occupied() {
            if o {
                let mut f = 1.0;
                for a in 0..n {
                    let l = t0[a].clamp(0.0, g.shape()[a] as f64).max(k[a] as f64);
                    let u = t1[a].clamp(0.0, g.shape()[a] as f64).min(k[a] as f64 + 1.0);
                    let part = u - l;
                    f *= if part > 1e-9 { part } else { 0.0 };
                }
                total += f;
            }
            for a in 0..n {
                k[a] += 1;
                if k[a] < g.shape()[a] {
                    break;
                }
                k[a] = 0;
            }
        }
        total
    }

    /// The prefix-count way alone, whatever the box's size.
    fn prefix_volume(g: &OccupancyGrid, t0: &[f64], t1: &[f64]) -> f64 {
        g.span(t0, t1).map_or(0.0, |s| g.covered_by_prefix(&s))
    }
}
