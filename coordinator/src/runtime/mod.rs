//! The coordinator's own threads: the pool that moves checkpoint bytes and
//! serves the web ([`bulk_pool`]), blocking calls off the async threads
//! ([`blocking`]), and the priority the project gives the threads it
//! creates ([`priority`]). Nothing here touches a thread the project did
//! not create.

pub mod blocking;
pub mod bulk_pool;
pub mod priority;
