//! The one error type of the numerics: every bad input is named, nothing panics.

use thiserror::Error;

/// Everything that can go wrong in the model, with what was wrong.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ModelError {
    /// A parameter or specification is out of its domain.
    #[error("invalid {what}: {why}")]
    Invalid {
        /// What was given (e.g. `cells`, `receptive field width`).
        what: String,
        /// Why it is rejected.
        why: String,
    },
    /// A vector or array has the wrong length.
    #[error("{what} has {got} components, expected {expected}")]
    Dimension {
        /// What was given.
        what: String,
        /// The length the model needs.
        expected: usize,
        /// The length that came.
        got: usize,
    },
    /// A number is NaN or infinite.
    #[error("{what} contains a non-finite number (NaN or infinity) at component {index}")]
    NotFinite {
        /// What was given.
        what: String,
        /// The first offending component.
        index: usize,
    },
    /// A point lies outside the discretized box.
    #[error("{what} {point:?} lies outside the box {lower:?}..{upper:?}")]
    OutsideBox {
        /// Which point (`state`, `target`, `start`).
        what: String,
        /// The point.
        point: Vec<f64>,
        /// Lower box corner.
        lower: Vec<f64>,
        /// Upper box corner.
        upper: Vec<f64>,
    },
    /// A point lies inside an obstacle, or its receptive field touches no free-space neuron.
    #[error("{what} {point:?} lies inside an obstacle")]
    InObstacle {
        /// Which point.
        what: String,
        /// The point.
        point: Vec<f64>,
    },
    /// Start and target are in different connected components of free space.
    #[error("no path: the {start_what} and the target lie in different connected components of free space (components {start_component} and {target_component})")]
    NoPath {
        /// Usually `state` or `start`.
        start_what: String,
        /// Component of the start.
        start_component: usize,
        /// Component of the target.
        target_component: usize,
    },
    /// Start and target are connected in the world, but only through a passage this lattice does
    /// not keep open ([`crate::model::passage`]).
    #[error("no path on this lattice: the target is connected to the plant only through a passage near {:?} (between {}) that the lattice of cells {:?} does not keep open; cells {:?} would keep it", .0.near, .0.between, .0.cells, .0.keep)]
    Passage(Box<Passage>),
    /// A relaxation did not reach its residual within its iteration budget.
    #[error("solver {solver} did not converge: relative residual {residual:e} after {iterations} iterations (asked for {tolerance:e})")]
    NotConverged {
        /// Solver name.
        solver: String,
        /// Iterations spent.
        iterations: usize,
        /// Residual reached.
        residual: f64,
        /// Residual asked for.
        tolerance: f64,
    },
    /// An iterative relaxation used its whole budget (iterations, or iterations × neurons)
    /// before reaching its residual.
    #[error("solver {solver} used its whole budget before converging: {iterations} iterations on {neurons} neurons (limits.max_relax_work = {max_work} iterations x neurons, 0 = none; defaults.relax_max_iterations = {max_iterations}), residual {residual:e}; the auto solver, or a coarser lattice, stays within it")]
    RelaxWork {
        /// Solver name.
        solver: String,
        /// Iterations spent.
        iterations: usize,
        /// Neurons of the solve.
        neurons: usize,
        /// The budget (iterations × neurons).
        max_work: u64,
        /// The iteration budget.
        max_iterations: usize,
        /// Residual reached.
        residual: f64,
    },
    /// A solver's set-up (a factorization, a hierarchy) would take more memory than the
    /// budget it runs within allows: found after the symbolic analysis, before the numeric
    /// work.
    #[error("the {solver} solver's set-up needs {bytes} bytes; {why} (limits.max_total_memory_bytes): a coarser lattice or the auto solver stays within it")]
    SetupMemory {
        /// Solver name.
        solver: String,
        /// Bytes the set-up needs.
        bytes: u64,
        /// What refused them.
        why: String,
    },
    /// The work was stopped because its result is no longer wanted (its request was cancelled,
    /// its session closed).
    #[error("stopped: the {0} is no longer wanted")]
    Cancelled(String),
    /// A map file or occupancy array is malformed.
    #[error("malformed map {source_name}: {why}")]
    Map {
        /// File name or `occupancy`.
        source_name: String,
        /// What is wrong (with the line where known).
        why: String,
    },
    /// Learned command connections do not fit this controller.
    #[error("weights mismatch: {0}")]
    WeightsMismatch(String),
    /// An input/output failure while reading or writing a file.
    #[error("i/o error on {path}: {why}")]
    Io {
        /// The file.
        path: String,
        /// The operating system's message.
        why: String,
    },
}

/// A passage the lattice does not keep ([`ModelError::Passage`]; boxed, so that every result of
/// the model stays small).
#[derive(Debug, Clone, PartialEq)]
pub struct Passage {
    /// A point of the passage.
    pub near: Vec<f64>,
    /// The obstacles nearest to it, as the request names them.
    pub between: String,
    /// The lattice's cells per axis.
    pub cells: Vec<usize>,
    /// Cells per axis of a lattice that keeps the passage open.
    pub keep: Vec<usize>,
}

impl ModelError {
    /// Shorthand for [`ModelError::Invalid`].
    pub fn invalid(what: impl Into<String>, why: impl Into<String>) -> Self {
        ModelError::Invalid {
            what: what.into(),
            why: why.into(),
        }
    }
}

/// Checks that `v` has `n` finite components.
pub fn check_vector(what: &str, v: &[f64], n: usize) -> Result<(), ModelError> {
    if v.len() != n {
        return Err(ModelError::Dimension {
            what: what.to_string(),
            expected: n,
            got: v.len(),
        });
    }
    check_finite(what, v)
}

/// Checks that every component of `v` is finite.
pub fn check_finite(what: &str, v: &[f64]) -> Result<(), ModelError> {
    match v.iter().position(|x| !x.is_finite()) {
        Some(index) => Err(ModelError::NotFinite {
            what: what.to_string(),
            index,
        }),
        None => Ok(()),
    }
}
