//! Outputs for people: status tables, pareto tables, CSV and JSON, plots,
//! store usage.

pub mod explain;
pub mod pages;
pub mod plot;
pub mod report;
pub mod status;
pub mod terminal;
pub mod usage;
