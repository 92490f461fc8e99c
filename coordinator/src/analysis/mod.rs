//! Pure statistics over runs: per-`w_j` summaries, fronts, attainment
//! surfaces and hypervolumes, and setting groups compared. Depends on nothing else in the crate.

pub mod adaptive;
pub mod aggregate;
pub mod bootstrap;
pub mod compare;
pub mod eaf;
pub mod pareto;
pub mod stats;
