//! Where a process joins the zenoh network: the command-line flags every zenoh command shares
//! (`serve`, `sim-robot`, `robot …`), flattened into each.

use std::path::PathBuf;

use clap::Args;
use mnav_robot::config::{Mode, Scouting, ZenohOptions};

/// Where this process joins the zenoh network.
#[derive(Debug, Args)]
pub struct ZenohArgs {
    /// A zenoh JSON5 config file to start from; the flags below override its values.
    #[arg(long, value_name = "FILE")]
    zenoh_config: Option<PathBuf>,
    /// Zenoh mode: peer (the default), client or router.
    #[arg(long)]
    mode: Option<Mode>,
    /// Listen on this endpoint, e.g. tcp/127.0.0.1:7447 (repeatable). Default: the loopback rendezvous.
    #[arg(long, value_name = "ENDPOINT")]
    listen: Vec<String>,
    /// Connect to this endpoint, e.g. tcp/127.0.0.1:7447 (repeatable).
    #[arg(long, value_name = "ENDPOINT")]
    connect: Vec<String>,
    /// Connect to a zenoh router (zenohd, rmw_zenohd), e.g. tcp/192.168.1.10:7447.
    #[arg(long, value_name = "ENDPOINT")]
    router: Option<String>,
    /// Find peers on the LAN by UDP multicast scouting (off by default: nothing leaves the machine).
    #[arg(long)]
    scout: bool,
    /// The network interface multicast scouting uses, e.g. eth0.
    #[arg(long, requires = "scout", value_name = "NAME")]
    scout_interface: Option<String>,
    /// Port of the default loopback rendezvous: listen there if it is free, else connect to it.
    #[arg(long, default_value_t = mnav_robot::config::DEFAULT_PORT, env = "MNAV_ZENOH_PORT")]
    zenoh_port: u16,
}

impl ZenohArgs {
    pub fn options(&self) -> ZenohOptions {
        ZenohOptions {
            config_file: self.zenoh_config.clone(),
            mode: self.mode,
            listen: self.listen.clone(),
            connect: self.connect.clone(),
            router: self.router.clone(),
            scouting: if self.scout {
                Scouting::Multicast {
                    interface: self.scout_interface.clone(),
                }
            } else {
                Scouting::Off
            },
            port: self.zenoh_port,
        }
    }

    /// Opens the session; also says where it listens and connects, for the log.
    pub fn open(&self) -> anyhow::Result<(zenoh::Session, String)> {
        let (session, endpoints) = mnav_robot::open_session(&self.options())?;
        let mut described = Vec::new();
        if !endpoints.listen.is_empty() {
            described.push(format!("listening on {}", endpoints.listen.join(", ")));
        }
        if !endpoints.connect.is_empty() {
            described.push(format!("connecting to {}", endpoints.connect.join(", ")));
        }
        if described.is_empty() {
            described.push("no endpoints".to_string());
        }
        Ok((session, described.join("; ")))
    }
}
