//! What commands print: stage timings and the final `--json` line.

use anyhow::Result;
use mnav_protocol::StageSeconds;
use serde::Serialize;

/// Seconds per named stage, collected as a command runs.
#[derive(Debug, Default)]
pub struct Stages(StageSeconds);

impl Stages {
    pub fn insert(&mut self, stage: &str, seconds: f64) {
        self.0.insert(stage.to_string(), seconds);
    }

    pub fn into_map(self) -> StageSeconds {
        self.0
    }
}

/// Prints one compact JSON line on stdout (the last line a `--json` command prints).
pub fn print_json_line(value: &impl Serialize) -> Result<()> {
    println!("{}", serde_json::to_string(value)?);
    Ok(())
}
