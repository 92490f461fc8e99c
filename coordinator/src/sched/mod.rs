//! Jobs and their lifecycle: typed ids, the job state machine, sweep files,
//! the sled store, and the scheduler that writes the table through to the
//! store. Names no protobuf or tonic type.

pub mod attempts;
mod blob_sync;
pub mod blocking;
pub mod bulk_pool;
pub mod error;
pub mod file_bytes;
pub mod fsync_times;
pub mod ids;
pub mod jobs;
pub mod live;
pub mod os_priority;
pub mod pace;
pub mod plausible;
pub mod requests;
pub mod revision;
pub mod run_files;
pub mod run_info;
pub mod runs;
pub mod scheduler;
pub mod session;
pub mod snapshot;
pub mod standing;
pub mod store;
mod store_bulk;
mod store_bulk_layout;
mod store_open;
mod store_records;
pub mod sweep_file;
mod write_order;
