//! The discretizing layer's geometry: neuron centres `c_i` and the neighbour graph (Sec. 2.1, 3.1).
//!
//! [`Discretization`] is the general contract (centres + neighbour lists), so that an irregular,
//! self-organized discretization can plug in; [`Lattice`] is the fast, regular case, whose neighbours
//! are computed from index arithmetic and never stored.

use super::error::{check_vector, ModelError};

/// Largest number of neurons a discretization may have (indices are stored as `u32`).
pub const MAX_NEURONS: usize = (u32::MAX as usize) / 2;

/// A set of spatially tuned discretizing neurons and their neighbouring connections.
pub trait Discretization: Send + Sync {
    /// Dimension n of the state space.
    fn dim(&self) -> usize;
    /// Number of discretizing neurons.
    fn len(&self) -> usize;
    /// True when there are no neurons (never for a valid discretization).
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// The box the neurons cover and their spacing.
    fn extent(&self) -> &Extent;
    /// Lower corner of the box the neurons cover.
    fn lower(&self) -> &[f64] {
        &self.extent().lower
    }
    /// Upper corner of the box the neurons cover.
    fn upper(&self) -> &[f64] {
        &self.extent().upper
    }
    /// Characteristic neuron spacing along each axis; receptive-field widths are measured in it.
    fn spacing(&self) -> &[f64] {
        &self.extent().spacing
    }
    /// Writes the centre `c_i` of neuron `i` into `out` (length [`dim`](Self::dim)).
    fn centre(&self, i: usize, out: &mut [f64]);
    /// Calls `f(j, id)` for every neighbour j of neuron i (the set N_i), where `id` numbers the
    /// directed connection (i, j) uniquely in `0..connection_ids()`; interneurons and command
    /// connections are stored by it.
    fn for_each_connection(&self, i: usize, f: &mut dyn FnMut(usize, usize));
    /// Size of the directed-connection id space (ids may be sparse, e.g. at lattice borders).
    fn connection_ids(&self) -> usize;
    /// Calls `f(id, g_ij)` for every directed connection (i, j) with id `id`, `g_ij = c_j − c_i`
    /// its geometry vector (the direction its command connection should move the plant).
    fn for_each_connection_vector(&self, f: &mut dyn FnMut(usize, &[f64])) {
        let n = self.dim();
        let (mut ci, mut cj, mut g) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
        for i in 0..self.len() {
            self.centre(i, &mut ci);
            self.for_each_connection(i, &mut |j, id| {
                self.centre(j, &mut cj);
                for k in 0..n {
                    g[k] = cj[k] - ci[k];
                }
                f(id, &g);
            });
        }
    }
    /// Calls `f(j)` for every neighbour j of neuron i.
    fn for_each_neighbour(&self, i: usize, f: &mut dyn FnMut(usize)) {
        self.for_each_connection(i, &mut |j, _| f(j));
    }
    /// Appends to `out` every neuron whose centre lies within `radius` spacings of `q`
    /// (distance measured per axis in units of [`spacing`](Self::spacing)).
    fn near(&self, q: &[f64], radius: f64, out: &mut Vec<usize>);
    /// The neuron whose centre is nearest to `q` (in spacing units).
    fn nearest(&self, q: &[f64]) -> usize;
    /// Upper bound on the number of neighbours of any neuron.
    fn max_neighbours(&self) -> usize;

    /// The centre of neuron `i` as a new vector (convenience; not for hot loops).
    fn centre_vec(&self, i: usize) -> Vec<f64> {
        let mut c = vec![0.0; self.dim()];
        self.centre(i, &mut c);
        c
    }

    /// Checks that `q` is a finite point of the right dimension inside the box.
    fn check_point(&self, what: &str, q: &[f64]) -> Result<(), ModelError> {
        check_vector(what, q, self.dim())?;
        let (lo, up) = (self.lower(), self.upper());
        if q.iter()
            .zip(lo.iter().zip(up))
            .any(|(x, (l, u))| *x < *l || *x > *u)
        {
            return Err(ModelError::OutsideBox {
                what: what.to_string(),
                point: q.to_vec(),
                lower: lo.to_vec(),
                upper: up.to_vec(),
            });
        }
        Ok(())
    }
}

/// The box `lower..upper` a discretization covers and the characteristic spacing of its neurons
/// per axis.
#[derive(Debug, Clone, PartialEq)]
pub struct Extent {
    /// Lower corner.
    pub lower: Vec<f64>,
    /// Upper corner.
    pub upper: Vec<f64>,
    /// Spacing per axis.
    pub spacing: Vec<f64>,
}

/// Euclidean distance.
pub fn dist(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).powi(2))
        .sum::<f64>()
        .sqrt()
}

/// A regular lattice of neurons over a box: along an axis with k cells, neuron i sits at
/// `lower + (i + 0.5)(upper - lower)/k`, so a k-cell occupancy map and the lattice line up one to one.
/// Neurons are numbered with axis 0 varying fastest.
#[derive(Debug, Clone, PartialEq)]
pub struct Lattice {
    extent: Extent,
    cells: Vec<usize>,
    strides: Vec<usize>,
    len: usize,
    diagonal: bool,
}

/// Most axes of a lattice.
pub const MAX_AXES: usize = 16;

/// Axes whose width (or spacing) squared overflows, or whose spacing is below the resolution of
/// its coordinates, make distances infinite or neurons coincide: every tick would then fail.
fn check_axis(a: usize, lower: f64, upper: f64, cells: usize) -> Result<(), ModelError> {
    let width = upper - lower;
    let h = width / cells as f64;
    // distances over up to 16 axes stay finite: (4 w)^2 must be
    let finite = width.is_finite() && (4.0 * width).powi(2).is_finite();
    let resolved =
        h * h >= f64::MIN_POSITIVE && h > 8.0 * f64::EPSILON * lower.abs().max(upper.abs());
    if finite && resolved {
        Ok(())
    } else {
        Err(ModelError::invalid(
            "box",
            format!(
                "axis {a} from {lower:e} to {upper:e} with {cells} cells: the width must be at \
                 most 1e150 and each spacing resolvable in its coordinates"
            ),
        ))
    }
}

impl Lattice {
    /// A lattice with `cells[a]` neurons along axis `a` of the box `lower..upper`, with the 2n axis
    /// neighbours (or, with `diagonal`, all 3^n - 1 neighbours of the surrounding cube).
    pub fn new(
        lower: &[f64],
        upper: &[f64],
        cells: &[usize],
        diagonal: bool,
    ) -> Result<Self, ModelError> {
        let n = cells.len();
        if n == 0 {
            return Err(ModelError::invalid("cells", "need at least one axis"));
        }
        if n > MAX_AXES {
            return Err(ModelError::invalid(
                "cells",
                format!("{n} axes; at most {MAX_AXES} are supported"),
            ));
        }
        check_vector("lower", lower, n)?;
        check_vector("upper", upper, n)?;
        let mut len: usize = 1;
        for (a, &k) in cells.iter().enumerate() {
            if k < 2 {
                return Err(ModelError::invalid(
                    "cells",
                    format!("axis {a} has {k} cells; at least 2 are needed"),
                ));
            }
            len = len
                .checked_mul(k)
                .filter(|&l| l <= MAX_NEURONS)
                .ok_or_else(|| {
                    ModelError::invalid(
                        "cells",
                        format!("{cells:?} is more than {MAX_NEURONS} neurons"),
                    )
                })?;
            if upper[a] <= lower[a] {
                return Err(ModelError::invalid(
                    "box",
                    format!(
                        "upper[{a}] = {} is not above lower[{a}] = {}",
                        upper[a], lower[a]
                    ),
                ));
            }
            check_axis(a, lower[a], upper[a], k)?;
        }
        if diagonal && n > 8 {
            return Err(ModelError::invalid(
                "diagonal neighbours",
                "3^n - 1 neighbours per neuron is too many beyond 8 axes",
            ));
        }
        let spacing = (0..n)
            .map(|a| (upper[a] - lower[a]) / cells[a] as f64)
            .collect();
        let mut strides = vec![1usize; n];
        for a in 1..n {
            strides[a] = strides[a - 1] * cells[a - 1];
        }
        Ok(Lattice {
            extent: Extent {
                lower: lower.to_vec(),
                upper: upper.to_vec(),
                spacing,
            },
            cells: cells.to_vec(),
            strides,
            len,
            diagonal,
        })
    }

    /// The unit box `[0,1]^n` with `k` cells per axis and axis neighbours.
    pub fn unit(n: usize, k: usize) -> Result<Self, ModelError> {
        Lattice::new(&vec![0.0; n], &vec![1.0; n], &vec![k; n], false)
    }

    /// Neurons per axis.
    pub fn cells(&self) -> &[usize] {
        &self.cells
    }

    /// Index strides (axis 0 has stride 1).
    pub fn strides(&self) -> &[usize] {
        &self.strides
    }

    /// True when diagonal neighbours are connected.
    pub fn diagonal(&self) -> bool {
        self.diagonal
    }

    /// Lattice coordinates of neuron `i`.
    pub fn coords(&self, mut i: usize, out: &mut [usize]) {
        for (a, o) in out.iter_mut().enumerate() {
            *o = i % self.cells[a];
            i /= self.cells[a];
        }
    }

    /// Neuron index of lattice coordinates.
    pub fn index(&self, coords: &[usize]) -> usize {
        coords.iter().zip(&self.strides).map(|(c, s)| c * s).sum()
    }

    /// Continuous lattice coordinate of `x` along axis `a` (neuron centres at integers).
    fn lattice_coord(&self, a: usize, x: f64) -> f64 {
        (x - self.extent.lower[a]) / self.extent.spacing[a] - 0.5
    }
}

impl Discretization for Lattice {
    fn dim(&self) -> usize {
        self.cells.len()
    }
    fn len(&self) -> usize {
        self.len
    }
    fn extent(&self) -> &Extent {
        &self.extent
    }
    fn centre(&self, mut i: usize, out: &mut [f64]) {
        for (a, o) in out.iter_mut().enumerate() {
            let k = i % self.cells[a];
            i /= self.cells[a];
            *o = self.extent.lower[a] + (k as f64 + 0.5) * self.extent.spacing[a];
        }
    }
    fn for_each_connection(&self, i: usize, f: &mut dyn FnMut(usize, usize)) {
        let n = self.cells.len();
        let base = i * self.max_neighbours();
        if !self.diagonal {
            let mut rest = i;
            for a in 0..n {
                let k = rest % self.cells[a];
                rest /= self.cells[a];
                if k > 0 {
                    f(i - self.strides[a], base + 2 * a);
                }
                if k + 1 < self.cells[a] {
                    f(i + self.strides[a], base + 2 * a + 1);
                }
            }
            return;
        }
        let mut c = [0usize; 16];
        self.coords(i, &mut c[..n]);
        let total = 3usize.pow(n as u32);
        'offsets: for code in 0..total {
            if code == total / 2 {
                continue; // the all-zero offset is the neuron itself
            }
            let id = base + if code < total / 2 { code } else { code - 1 };
            let mut j = 0usize;
            let mut m = code;
            for a in 0..n {
                let d = (m % 3) as isize - 1;
                m /= 3;
                let ca = c[a] as isize + d;
                if ca < 0 || ca >= self.cells[a] as isize {
                    continue 'offsets;
                }
                j += ca as usize * self.strides[a];
            }
            f(j, id);
        }
    }
    fn connection_ids(&self) -> usize {
        self.len * self.max_neighbours()
    }
    fn near(&self, q: &[f64], radius: f64, out: &mut Vec<usize>) {
        let n = self.cells.len();
        let mut lo = [0usize; 16];
        let mut hi = [0usize; 16];
        let mut t = [0.0f64; 16];
        for a in 0..n {
            t[a] = self.lattice_coord(a, q[a]);
            let l = (t[a] - radius).ceil().max(0.0);
            let h = (t[a] + radius).floor().min((self.cells[a] - 1) as f64);
            if h < l {
                return;
            }
            lo[a] = l as usize;
            hi[a] = h as usize;
        }
        let r2 = radius * radius;
        let mut c = lo;
        loop {
            let d2: f64 = (0..n).map(|a| (c[a] as f64 - t[a]).powi(2)).sum();
            if d2 <= r2 {
                out.push(self.index(&c[..n]));
            }
            // odometer over the bounding box
            let mut a = 0;
            loop {
                if a == n {
                    return;
                }
                if c[a] < hi[a] {
                    c[a] += 1;
                    break;
                }
                c[a] = lo[a];
                a += 1;
            }
        }
    }
    fn nearest(&self, q: &[f64]) -> usize {
        let mut i = 0;
        for a in 0..self.cells.len() {
            let k = self
                .lattice_coord(a, q[a])
                .round()
                .clamp(0.0, (self.cells[a] - 1) as f64) as usize;
            i += k * self.strides[a];
        }
        i
    }
    fn max_neighbours(&self) -> usize {
        if self.diagonal {
            3usize.pow(self.cells.len() as u32) - 1
        } else {
            2 * self.cells.len()
        }
    }
}

/// A general discretization: arbitrary centres and neighbour lists, e.g. from a self-organizing map.
/// Look-ups are brute force; use [`Lattice`] for regular grids.
#[derive(Debug, Clone, PartialEq)]
pub struct GraphDiscretization {
    dim: usize,
    centres: Vec<f64>,
    offsets: Vec<usize>,
    neighbours: Vec<usize>,
    extent: Extent,
}

impl GraphDiscretization {
    /// Neurons with `centres` (row-major, `dim` per neuron) and symmetric `neighbours` lists, covering
    /// the box `lower..upper`, with characteristic `spacing` per axis.
    pub fn new(
        dim: usize,
        centres: Vec<f64>,
        neighbours: Vec<Vec<usize>>,
        lower: &[f64],
        upper: &[f64],
        spacing: &[f64],
    ) -> Result<Self, ModelError> {
        if dim == 0 || centres.len() % dim != 0 {
            return Err(ModelError::invalid(
                "centres",
                format!(
                    "{} numbers do not make centres of dimension {dim}",
                    centres.len()
                ),
            ));
        }
        let len = centres.len() / dim;
        if len == 0 || len > MAX_NEURONS {
            return Err(ModelError::invalid("centres", format!("{len} neurons")));
        }
        if neighbours.len() != len {
            return Err(ModelError::Dimension {
                what: "neighbour lists".into(),
                expected: len,
                got: neighbours.len(),
            });
        }
        check_vector("centres", &centres, centres.len())?;
        check_vector("lower", lower, dim)?;
        check_vector("upper", upper, dim)?;
        check_vector("spacing", spacing, dim)?;
        if spacing.iter().any(|h| *h <= 0.0) {
            return Err(ModelError::invalid("spacing", "must be positive"));
        }
        let mut offsets = vec![0];
        let mut flat = Vec::new();
        for (i, list) in neighbours.iter().enumerate() {
            for &j in list {
                if j >= len || j == i {
                    return Err(ModelError::invalid(
                        "neighbours",
                        format!("neuron {i} lists neighbour {j}"),
                    ));
                }
                if !neighbours[j].contains(&i) {
                    return Err(ModelError::invalid(
                        "neighbours",
                        format!("{i} -> {j} has no reverse connection"),
                    ));
                }
                flat.push(j);
            }
            offsets.push(flat.len());
        }
        Ok(GraphDiscretization {
            dim,
            centres,
            offsets,
            neighbours: flat,
            extent: Extent {
                lower: lower.to_vec(),
                upper: upper.to_vec(),
                spacing: spacing.to_vec(),
            },
        })
    }

    /// The same neurons and connections as a lattice (useful to test the general path).
    pub fn from_lattice(l: &Lattice) -> Self {
        let n = l.dim();
        let mut centres = vec![0.0; l.len() * n];
        let mut lists = Vec::with_capacity(l.len());
        for i in 0..l.len() {
            l.centre(i, &mut centres[i * n..(i + 1) * n]);
            let mut v = Vec::new();
            l.for_each_neighbour(i, &mut |j| v.push(j));
            lists.push(v);
        }
        GraphDiscretization::new(n, centres, lists, l.lower(), l.upper(), l.spacing())
            .expect("a lattice is a valid graph")
    }

    fn scaled_d2(&self, i: usize, q: &[f64]) -> f64 {
        let c = &self.centres[i * self.dim..(i + 1) * self.dim];
        c.iter()
            .zip(q)
            .zip(&self.extent.spacing)
            .map(|((c, q), h)| ((c - q) / h).powi(2))
            .sum()
    }
}

impl Discretization for GraphDiscretization {
    fn dim(&self) -> usize {
        self.dim
    }
    fn len(&self) -> usize {
        self.offsets.len() - 1
    }
    fn extent(&self) -> &Extent {
        &self.extent
    }
    fn centre(&self, i: usize, out: &mut [f64]) {
        out.copy_from_slice(&self.centres[i * self.dim..(i + 1) * self.dim]);
    }
    fn for_each_connection(&self, i: usize, f: &mut dyn FnMut(usize, usize)) {
        for id in self.offsets[i]..self.offsets[i + 1] {
            f(self.neighbours[id], id);
        }
    }
    fn connection_ids(&self) -> usize {
        self.neighbours.len()
    }
    fn near(&self, q: &[f64], radius: f64, out: &mut Vec<usize>) {
        let r2 = radius * radius;
        out.extend((0..self.len()).filter(|&i| self.scaled_d2(i, q) <= r2));
    }
    fn nearest(&self, q: &[f64]) -> usize {
        (0..self.len())
            .min_by(|&a, &b| self.scaled_d2(a, q).total_cmp(&self.scaled_d2(b, q)))
            .unwrap_or(0)
    }
    fn max_neighbours(&self) -> usize {
        self.offsets
            .windows(2)
            .map(|w| w[1] - w[0])
            .max()
            .unwrap_or(0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn centres_line_up_with_cells() {
        let l = Lattice::new(&[0.0, -1.0], &[1.0, 1.0], &[4, 2], false).unwrap();
        assert_eq!(l.centre_vec(0), vec![0.125, -0.5]);
        assert_eq!(l.centre_vec(5), vec![0.375, 0.5]);
        assert_eq!(l.nearest(&[0.9, 0.7]), 7);
    }

    #[test]
    fn axis_and_diagonal_neighbours() {
        let l = Lattice::unit(2, 3).unwrap();
        let mut v = vec![];
        l.for_each_neighbour(4, &mut |j| v.push(j));
        v.sort();
        assert_eq!(v, vec![1, 3, 5, 7]);
        let d = Lattice::new(&[0.0; 2], &[1.0; 2], &[3, 3], true).unwrap();
        let mut v = vec![];
        d.for_each_neighbour(0, &mut |j| v.push(j));
        v.sort();
        assert_eq!(v, vec![1, 3, 4]);
    }

    #[test]
    fn near_finds_the_ball() {
        let l = Lattice::unit(3, 10).unwrap();
        let mut v = vec![];
        l.near(&[0.5, 0.5, 0.5], 1.0, &mut v);
        // centres at 0.45/0.55 on each axis: the 8 surrounding neurons are within sqrt(3)*0.5 < 1
        assert_eq!(v.len(), 8);
        let g = GraphDiscretization::from_lattice(&l);
        let mut w = vec![];
        g.near(&[0.5, 0.5, 0.5], 1.0, &mut w);
        assert_eq!(v, w);
    }

    #[test]
    fn bad_lattices_are_named() {
        assert!(matches!(
            Lattice::unit(2, 0),
            Err(ModelError::Invalid { .. })
        ));
        assert!(matches!(
            Lattice::new(&[0.0], &[f64::NAN], &[4], false),
            Err(ModelError::NotFinite { .. })
        ));
        assert!(Lattice::new(&[0.0; 3], &[1.0; 3], &[100_000; 3], false).is_err());
        assert!(Lattice::new(&[1.0], &[0.0], &[4], false).is_err());
        let l = Lattice::unit(2, 4).unwrap();
        assert!(matches!(
            l.check_point("state", &[0.5, 1.5]),
            Err(ModelError::OutsideBox { .. })
        ));
        assert!(matches!(
            l.check_point("state", &[0.5]),
            Err(ModelError::Dimension { .. })
        ));
    }
}
