//! Outputs for people: status tables, pareto reports (tables, CSV and
//! JSON), plots, the dashboard's pages, errors with hints, and a store's
//! disk use, collection and upgrade.

pub mod clock;
pub mod disk;
pub mod explain;
pub mod pages;
pub mod plot;
pub mod report;
pub mod status;
pub mod terminal;
