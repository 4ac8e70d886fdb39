//! The errors of the GPU backend and the crate's result alias.

/// Errors of the GPU backend.
#[derive(Debug, thiserror::Error)]
pub enum GpuError {
    /// No adapter of the requested kind.
    #[error("no {wanted} adapter found (adapters present: {present})")]
    NoAdapter {
        /// What was asked for.
        wanted: &'static str,
        /// Every adapter wgpu reported, `name (type, backend)`.
        present: String,
    },
    /// The adapter refused a device.
    #[error("cannot open the GPU device: {0}")]
    Device(String),
    /// The device was lost; use the CPU path.
    #[error("the GPU device was lost: {0}")]
    Lost(String),
    /// A wgpu validation or out-of-memory error.
    #[error("GPU error: {0}")]
    Wgpu(String),
    /// Inputs that do not fit the kernels.
    #[error("{0}")]
    Input(String),
}

/// Result alias of this crate.
pub type Result<T> = std::result::Result<T, GpuError>;
