//! The paper's model as pure numerics: no async runtime, no RPC, no shared memory here.
//!
//! | paper | module |
//! |---|---|
//! | discretizing neurons, neighbour graph, geometry vectors (Sec. 2.1, 3.1) | [`grid`] |
//! | coarse coding, start/target activities (Sec. 3.1) | [`coding`] |
//! | obstacles, inactive neurons (Sec. 3.1); passages a lattice does not keep | [`obstacles`], [`freespace`], [`passage`] |
//! | the discretizing layer: coding, field, guard, one tick (Sec. 3.1, 3.3) | [`discretizing`] |
//! | external flow, equilibrium (Eq. 4) | [`field`], [`relax`] |
//! | interneurons, activity flow, planned speed (Eq. 5–8) | [`interneuron`] |
//! | control neurons, command connections (Eq. 14–16) | [`control`] |
//! | Hebbian learning from motor babbling (Sec. 3.4), runs with progress | [`learning`], [`babbling`] |
//! | plants, Eq. 1 and Eq. 17 | [`plant`] |
//! | the closed loop (Sec. 3.3, Steps 1–4) | [`closed_loop`] |
//! | obstacles that change online: a fleet's other robots in one robot's field (Sec. 3.1) | [`fleet`] |
//! | the paper as printed, or the engineered defaults | [`preset`] |

pub mod babbling;
pub mod closed_loop;
pub mod coding;
pub mod control;
pub mod discretizing;
pub mod error;
pub mod field;
pub mod fleet;
pub mod freespace;
pub mod grid;
pub mod interneuron;
pub mod learning;
pub mod obstacles;
pub mod passage;
pub mod plant;
pub mod preset;
pub mod relax;
pub mod rng;

pub use error::ModelError;
