//! The scheduler: the job table in memory, written through to the store in
//! the order its transitions happened ([`write_order`]), with the pace of
//! each lease ([`pace`]) and the time the open work takes at it
//! ([`forecast`]), live training curves ([`live`]), the plausibility
//! of reports ([`plausible`]), the workers held back after faults of their
//! own ([`quarantine`]), the rate registrations are taken at
//! ([`registrations`]) and the requests it answers ([`requests`]).
//! Names no protobuf or tonic type.

pub mod forecast;
pub mod live;
pub mod pace;
pub mod plausible;
pub mod quarantine;
pub mod registrations;
pub mod requests;
pub mod scheduler;
mod write_order;
