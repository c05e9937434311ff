//! The free space F: the active discretizing neurons and their neighbouring connections, stored
//! compressed (only active neurons, CSR adjacency), with connected components.
//!
//! Spreading activation (Eq. 4) couples each active neuron to its active neighbours with unit
//! strength, so the equilibrium solves `L σ = I` with L the graph Laplacian of F. Inactive neurons
//! are simply not coupled: the Neumann wall.

use super::error::ModelError;
use super::grid::Discretization;
use std::sync::atomic::{AtomicU64, Ordering};

/// Marks a neuron that is not in F.
pub const INACTIVE: u32 = u32::MAX;

static GENERATION: AtomicU64 = AtomicU64::new(1);

/// The active neurons of a discretization and their connections.
#[derive(Debug, Clone)]
pub struct FreeSpace {
    generation: u64,
    neurons: usize,
    active: Vec<u32>,
    slot: Vec<u32>,
    offsets: Vec<u32>,
    adjacency: Vec<u32>,
    component: Vec<u32>,
    component_sizes: Vec<usize>,
    /// Per slot: true when the neuron's cell is partly covered by an obstacle (empty when none
    /// is); the descent reading steers through such a cell along its centre lines only.
    partial: Vec<bool>,
}

/// How a lattice's neurons cover a world: which are active, which of those are partly covered,
/// and which connections between active neurons are cut (a step along them would cut through an
/// obstacle).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Layout {
    /// Active neurons.
    pub mask: Vec<bool>,
    /// Neurons whose cell is partly covered (empty = none).
    pub partial: Vec<bool>,
    /// Cut connections `(i, j)` with `i < j`, sorted.
    pub cut: Vec<(u32, u32)>,
}

impl Layout {
    /// Every neuron of `mask` active, none partly covered, nothing cut.
    pub fn plain(mask: Vec<bool>) -> Self {
        Layout {
            mask,
            partial: vec![],
            cut: vec![],
        }
    }

    /// True when the connection between neurons `i` and `j` is not cut (whether or not they are
    /// active).
    pub fn linked(&self, i: usize, j: usize) -> bool {
        let key = (i.min(j) as u32, i.max(j) as u32);
        self.cut.binary_search(&key).is_err()
    }

    /// True when neuron `i` is partly covered.
    pub fn is_partial(&self, i: usize) -> bool {
        self.partial.get(i).copied().unwrap_or(false)
    }
}

impl FreeSpace {
    /// Builds F from the neurons whose `mask` entry is true.
    pub fn new(disc: &dyn Discretization, mask: &[bool]) -> Result<Self, ModelError> {
        FreeSpace::with_layout(disc, &Layout::plain(mask.to_vec()))
    }

    /// Builds F from a [`Layout`]: its active neurons, joined by every neighbour connection that
    /// the layout does not cut.
    pub fn with_layout(disc: &dyn Discretization, layout: &Layout) -> Result<Self, ModelError> {
        let mask = &layout.mask;
        if mask.len() != disc.len()
            || !(layout.partial.is_empty() || layout.partial.len() == disc.len())
        {
            return Err(ModelError::Dimension {
                what: "active mask".into(),
                expected: disc.len(),
                got: if mask.len() != disc.len() {
                    mask.len()
                } else {
                    layout.partial.len()
                },
            });
        }
        let mut slot = vec![INACTIVE; disc.len()];
        let mut active = Vec::with_capacity(mask.iter().filter(|m| **m).count());
        for (i, _) in mask.iter().enumerate().filter(|(_, m)| **m) {
            slot[i] = active.len() as u32;
            active.push(i as u32);
        }
        if active.is_empty() {
            return Err(ModelError::invalid(
                "obstacles",
                "they cover every neuron: there is no free space",
            ));
        }
        let mut offsets = Vec::with_capacity(active.len() + 1);
        offsets.push(0u32);
        let mut adjacency = Vec::with_capacity(active.len() * disc.max_neighbours());
        for &i in &active {
            disc.for_each_neighbour(i as usize, &mut |j| {
                if slot[j] != INACTIVE && (layout.cut.is_empty() || layout.linked(i as usize, j)) {
                    adjacency.push(slot[j]);
                }
            });
            if adjacency.len() > u32::MAX as usize {
                return Err(ModelError::invalid("free space", "too many connections"));
            }
            offsets.push(adjacency.len() as u32);
        }
        adjacency.shrink_to_fit();
        let partial = if layout.partial.iter().any(|p| *p) {
            active.iter().map(|&i| layout.partial[i as usize]).collect()
        } else {
            vec![]
        };
        let mut fs = FreeSpace {
            generation: GENERATION.fetch_add(1, Ordering::Relaxed),
            neurons: disc.len(),
            active,
            slot,
            offsets,
            adjacency,
            component: vec![],
            component_sizes: vec![],
            partial,
        };
        fs.label_components();
        Ok(fs)
    }

    /// Every neuron active.
    pub fn all(disc: &dyn Discretization) -> Result<Self, ModelError> {
        FreeSpace::new(disc, &vec![true; disc.len()])
    }

    fn label_components(&mut self) {
        let n = self.active.len();
        let mut comp = vec![u32::MAX; n];
        let mut sizes = Vec::new();
        let mut stack = Vec::new();
        for s in 0..n {
            if comp[s] != u32::MAX {
                continue;
            }
            let c = sizes.len() as u32;
            comp[s] = c;
            stack.push(s as u32);
            let mut size = 0;
            while let Some(v) = stack.pop() {
                size += 1;
                for &w in self.neighbours(v as usize) {
                    if comp[w as usize] == u32::MAX {
                        comp[w as usize] = c;
                        stack.push(w);
                    }
                }
            }
            sizes.push(size);
        }
        self.component = comp;
        self.component_sizes = sizes;
    }

    /// A number unique to this layout; solvers key their caches on it.
    pub fn generation(&self) -> u64 {
        self.generation
    }
    /// Number of neurons in the discretization (active or not).
    pub fn neurons(&self) -> usize {
        self.neurons
    }
    /// Number of active neurons |F|.
    pub fn len(&self) -> usize {
        self.active.len()
    }
    /// True when F is empty (never: construction refuses it).
    pub fn is_empty(&self) -> bool {
        self.active.is_empty()
    }
    /// Neuron index of active slot `a`.
    pub fn neuron(&self, a: usize) -> usize {
        self.active[a] as usize
    }
    /// Active slot of neuron `i`, or `None` when it is inactive.
    pub fn slot(&self, i: usize) -> Option<usize> {
        match self.slot[i] {
            INACTIVE => None,
            s => Some(s as usize),
        }
    }
    /// The active-slot neighbours of active slot `a`.
    pub fn neighbours(&self, a: usize) -> &[u32] {
        &self.adjacency[self.offsets[a] as usize..self.offsets[a + 1] as usize]
    }
    /// True when active slots `a` and `b` are connected (neighbours whose connection is not cut).
    pub fn linked(&self, a: usize, b: usize) -> bool {
        self.neighbours(a).contains(&(b as u32))
    }
    /// True when the cell of active slot `a` is partly covered by an obstacle.
    pub fn is_partial(&self, a: usize) -> bool {
        self.partial.get(a).copied().unwrap_or(false)
    }
    /// True when some active neuron's cell is partly covered.
    pub fn has_partial(&self) -> bool {
        !self.partial.is_empty()
    }
    /// Degree (number of active neighbours) of slot `a`.
    pub fn degree(&self, a: usize) -> usize {
        (self.offsets[a + 1] - self.offsets[a]) as usize
    }
    /// CSR offsets of the adjacency (length `len() + 1`).
    pub fn offsets(&self) -> &[u32] {
        &self.offsets
    }
    /// CSR column indices of the adjacency.
    pub fn adjacency(&self) -> &[u32] {
        &self.adjacency
    }
    /// Number of directed connections (each undirected one counted twice).
    pub fn connections(&self) -> usize {
        self.adjacency.len()
    }
    /// Connected component of slot `a`.
    pub fn component(&self, a: usize) -> usize {
        self.component[a] as usize
    }
    /// Component label of every slot.
    pub fn components(&self) -> &[u32] {
        &self.component
    }
    /// Number of connected components.
    pub fn component_count(&self) -> usize {
        self.component_sizes.len()
    }
    /// Size of each component.
    pub fn component_sizes(&self) -> &[usize] {
        &self.component_sizes
    }
    /// Largest degree of an active neuron.
    pub fn max_degree(&self) -> usize {
        (0..self.len()).map(|a| self.degree(a)).max().unwrap_or(0)
    }

    /// y = L x, the unit-strength graph Laplacian of F (Eq. 4's coupling with the sign flipped).
    pub fn laplacian_apply(&self, x: &[f64], y: &mut [f64]) {
        for (a, ya) in y.iter_mut().enumerate() {
            let lo = self.offsets[a] as usize;
            let hi = self.offsets[a + 1] as usize;
            let mut s = (hi - lo) as f64 * x[a];
            for &b in &self.adjacency[lo..hi] {
                s -= x[b as usize];
            }
            *ya = s;
        }
    }

    /// Sets the mean of `x` to zero on every component; the Neumann equilibrium is defined up to one
    /// constant per component and this is the representative the solvers agree on.
    pub fn zero_mean(&self, x: &mut [f64]) {
        let mut sums = vec![0.0; self.component_count()];
        for (a, v) in x.iter().enumerate() {
            sums[self.component[a] as usize] += v;
        }
        for (s, n) in sums.iter_mut().zip(&self.component_sizes) {
            *s /= *n as f64;
        }
        for (a, v) in x.iter_mut().enumerate() {
            *v -= sums[self.component[a] as usize];
        }
    }

    /// True when `other` has the same active neurons, connections and partly covered cells.
    pub fn same_layout(&self, other: &FreeSpace) -> bool {
        self.active == other.active
            && self.offsets == other.offsets
            && self.adjacency == other.adjacency
            && self.partial == other.partial
    }

    /// Bytes held by this structure (for the memory figures).
    pub fn heap_bytes(&self) -> usize {
        4 * (self.active.len()
            + self.slot.len()
            + self.offsets.len()
            + self.adjacency.len()
            + self.component.len())
            + 8 * self.component_sizes.len()
            + self.partial.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::grid::Lattice;

    #[test]
    fn wall_splits_components() {
        let l = Lattice::unit(2, 5).unwrap();
        // a full wall at x index 2
        let mask: Vec<bool> = (0..25).map(|i| i % 5 != 2).collect();
        let f = FreeSpace::new(&l, &mask).unwrap();
        assert_eq!(f.len(), 20);
        assert_eq!(f.component_count(), 2);
        assert_eq!(f.component_sizes(), &[10, 10]);
        assert_ne!(
            f.component(f.slot(0).unwrap()),
            f.component(f.slot(4).unwrap())
        );
        assert!(f.slot(2).is_none());
        let x: Vec<f64> = (0..20).map(|a| a as f64).collect();
        let mut y = vec![0.0; 20];
        f.laplacian_apply(&x, &mut y);
        assert!(y.iter().sum::<f64>().abs() < 1e-12);
        assert!(FreeSpace::new(&l, &[false; 25]).is_err());
    }
}
