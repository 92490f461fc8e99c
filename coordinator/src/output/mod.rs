//! Outputs for people: status tables, pareto tables, CSV and JSON, plots,
//! store usage.

pub mod errors;
pub mod pages;
pub mod pareto;
pub mod pareto_table;
pub mod plot;
pub mod status;
pub mod terminal;
pub mod usage;
