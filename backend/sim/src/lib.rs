//! The built-in simulator (in progress).
pub mod house;
pub mod oracle;
pub mod render;
pub mod robot;
pub mod scene;
