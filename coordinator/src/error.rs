//! [`CoordError`]: why the scheduler refused a request. Its own layer names
//! no transport: `rpc` maps it to a gRPC status in one place, and the
//! binaries print it.

use crate::model::ids::ImplausibleId;
use crate::model::jobs::TableError;
use crate::model::sweep_file::SweepError;
use crate::model::worker_keys::SessionError;
use crate::store::StoreError;

/// Why a request was refused.
#[derive(Debug, thiserror::Error)]
pub enum CoordError {
    /// Malformed input; names the field.
    #[error("invalid `{field}`: {reason}")]
    Invalid {
        /// The field.
        field: String,
        /// What is wrong.
        reason: String,
    },
    /// A client's id cannot be one.
    #[error(transparent)]
    Id(#[from] ImplausibleId),
    /// A sweep file was refused.
    #[error(transparent)]
    Sweep(#[from] SweepError),
    /// The worker speaks another protocol version.
    #[error("protocol version {got} is not supported (this coordinator speaks {want})")]
    Version {
        /// The worker's.
        got: u32,
        /// Ours.
        want: u32,
    },
    /// A report from an attempt that does not hold the job.
    #[error(transparent)]
    Table(#[from] TableError),
    /// Unknown worker or sweep.
    #[error("unknown {what} `{id}`")]
    NotFound {
        /// What kind of thing.
        what: &'static str,
        /// Its id.
        id: String,
    },
    /// A call made as a worker without that worker's session key.
    #[error(transparent)]
    Session(#[from] SessionError),
    /// Work run off the async threads panicked.
    #[error("the handler panicked: {0}")]
    Panicked(String),
    /// The store failed.
    #[error(transparent)]
    Store(#[from] StoreError),
    /// Too many requests of a kind at once: ask again later.
    #[error("too many {what} at once: ask again in {retry_ms} ms")]
    Busy {
        /// What kind of request.
        what: &'static str,
        /// When one is free.
        retry_ms: u64,
    },
}
