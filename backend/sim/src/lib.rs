//! The built-in simulator (in progress).
pub mod house;
pub mod render;
pub mod scene;
