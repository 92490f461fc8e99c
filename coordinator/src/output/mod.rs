//! Outputs for people: status tables, pareto tables, CSV and JSON, plots.

pub mod pareto;
pub mod plot;
pub mod status;
