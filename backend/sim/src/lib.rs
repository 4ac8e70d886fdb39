//! The built-in simulator (in progress).
pub mod scene;
