//! The applications built on the library: the paper's experiments, the Moving AI scenarios, the
//! shared-memory demo, the dashboard's watch demo, the learning workflows, and the benches. The
//! binary's subcommands call into these; nothing below imports them.

pub mod bench;
pub mod demo;
pub mod learn;
pub mod plot;
pub mod reproduce;
pub mod scenarios;
pub mod watch;
