//! How async callers (the gRPC service, the HTTP routes) run scheduler
//! work: on tokio's blocking pool, because it may wait on sled or on the
//! disk, or compute a bootstrap; a panic there comes back as an error
//! instead of taking the handler down.

use crate::error::CoordError;

/// Runs `f` off the async threads and waits for it.
pub async fn blocking<T: Send + 'static>(
    f: impl FnOnce() -> Result<T, CoordError> + Send + 'static,
) -> Result<T, CoordError> {
    tokio::task::spawn_blocking(f).await.map_err(|e| CoordError::Panicked(e.to_string()))?
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn results_come_back_and_a_panic_is_an_error() {
        assert_eq!(blocking(|| Ok(7)).await.unwrap(), 7);
        let e = blocking::<()>(|| panic!("boom")).await.unwrap_err();
        assert!(matches!(e, CoordError::Panicked(_)), "{e}");
        assert!(e.to_string().contains("panicked"), "{e}");
    }
}
