//! Benchmark problems for the solvers: lattices with random obstacles, a start and a target in
//! the largest component of free space, and the lattice path between them (what `neuropilot
//! bench solve` measures and the solvers' tests relax), and the process's CPU time.

use crate::model::coding::CoarseCoder;
use crate::model::error::ModelError;
use crate::model::field::ExternalFlow;
use crate::model::freespace::FreeSpace;
use crate::model::grid::{Discretization, Lattice};
use crate::model::rng::Rng;
use std::collections::VecDeque;

/// One benchmark problem: lattice, free space, the plant's path and the target.
#[derive(Debug, Clone)]
pub struct Problem {
    /// The lattice over the unit box.
    pub lattice: Lattice,
    /// Free space after the random obstacles.
    pub space: FreeSpace,
    /// Neurons along the plant's path (start first, the target's neuron last).
    pub path: Vec<usize>,
    /// The target's neuron.
    pub target: usize,
}

impl Problem {
    /// Random obstacles on a unit-box lattice with `cells`; start and target in the largest
    /// component, the start as far (in lattice steps) from the target as possible.
    pub fn random(cells: &[usize], obstacles: f64, seed: u64) -> Result<Self, ModelError> {
        if !(0.0..1.0).contains(&obstacles) {
            return Err(ModelError::invalid(
                "obstacles",
                format!("{obstacles} (a probability in [0, 1))"),
            ));
        }
        let n = cells.len();
        let lattice = Lattice::new(&vec![0.0; n], &vec![1.0; n], cells, false)?;
        let mut rng = Rng::new(seed);
        let mask: Vec<bool> = (0..lattice.len())
            .map(|_| rng.uniform() >= obstacles)
            .collect();
        let space = FreeSpace::new(&lattice, &mask)?;
        drop(mask);
        let big = (0..space.component_count())
            .max_by_key(|&c| space.component_sizes()[c])
            .expect("free space is not empty");
        if space.component_sizes()[big] < 2 {
            return Err(ModelError::invalid(
                "obstacles",
                "free space has no component with two neurons",
            ));
        }
        let members: Vec<usize> = (0..space.len())
            .filter(|&a| space.component(a) == big)
            .collect();
        let target_slot = members[rng.below(members.len())];
        // breadth-first search from the target: the farthest slot is the start
        let mut parent = vec![u32::MAX; space.len()];
        parent[target_slot] = target_slot as u32;
        let mut queue = VecDeque::from([target_slot]);
        let mut last = target_slot;
        while let Some(a) = queue.pop_front() {
            last = a;
            for &b in space.neighbours(a) {
                if parent[b as usize] == u32::MAX {
                    parent[b as usize] = a as u32;
                    queue.push_back(b as usize);
                }
            }
        }
        let mut path = vec![space.neuron(last)];
        let mut a = last;
        while a != target_slot {
            a = parent[a] as usize;
            path.push(space.neuron(a));
        }
        Ok(Problem {
            lattice,
            target: space.neuron(target_slot),
            space,
            path,
        })
    }

    /// The plant's neuron at tick `k` (bouncing along the path, never onto the target itself).
    pub fn plant_at(&self, k: usize) -> usize {
        let m = self.path.len().saturating_sub(1).max(1); // positions 0..m-1
        if m == 1 {
            return self.path[0];
        }
        let period = 2 * (m - 1);
        let p = k % period;
        self.path[if p < m { p } else { period - p }]
    }

    /// The external flow with the plant at tick `k` (re-coding only the state when `flow` already
    /// holds this problem's target).
    pub fn flow_at(
        &self,
        coder: &CoarseCoder,
        k: usize,
        flow: &mut ExternalFlow,
        recode_target: bool,
    ) -> Result<(), ModelError> {
        let q = self.lattice.centre_vec(self.plant_at(k));
        let t = self.lattice.centre_vec(self.target);
        flow.update(
            &self.lattice,
            &self.space,
            coder,
            &q,
            recode_target.then_some(&t[..]),
        )
    }
}

/// CPU time of this process (every thread, including finished ones: the multigrid splits its
/// kernels over two threads) in seconds, nanosecond resolution (`CLOCK_PROCESS_CPUTIME_ID`).
pub fn process_cpu_seconds() -> Option<f64> {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes the timespec it is given and nothing else
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut ts) };
    (rc == 0).then_some(ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9)
}
