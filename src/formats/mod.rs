//! File formats, read and written with well-kept crates: map files into occupancy grids
//! ([`maps`]), learned command connections as weights files ([`weights`]) and the figures' CSV
//! tables ([`table`]).

pub mod maps;
pub mod table;
pub mod weights;
