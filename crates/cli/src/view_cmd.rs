//! `nemosplat view DIR`: serves a reconstruction to a browser (`nemosplat_view`): the 4D scene
//! rendered by Spark, with the water, the input cameras and the recorded frames.

use anyhow::{Context, Result};
use clap::Args;
use nemosplat_view::{Served, Server};
use std::net::{IpAddr, SocketAddr};
use std::path::PathBuf;

/// Arguments of `nemosplat view`.
#[derive(Debug, Args)]
pub struct ViewArgs {
    /// A reconstruction folder (what `reconstruct` writes).
    pub dir: PathBuf,
    /// Port to listen on (0: any free port, printed).
    #[arg(long, default_value_t = 8080)]
    pub port: u16,
    /// Address to listen on; the default serves this machine only.
    #[arg(long, default_value = "127.0.0.1")]
    pub host: IpAddr,
    /// Where the recorded frames are (default: the input named in the reconstruction's
    /// provenance, when it is a dataset folder or a folder of images).
    #[arg(long)]
    pub input: Option<PathBuf>,
}

/// Runs `nemosplat view` until interrupted.
pub fn run(a: &ViewArgs) -> Result<()> {
    let served = Served::open(&a.dir, a.input.as_deref())
        .with_context(|| format!("cannot serve {}", a.dir.display()))?;
    let frames = served.manifest.frames.len();
    let recorded = served.recorded.iter().filter(|r| r.is_some()).count();
    let server = Server::bind(served, SocketAddr::new(a.host, a.port))?;
    let addr = server.local_addr()?;
    println!(
        "serving {} ({frames} frames, {recorded} recorded frames found) at http://{addr}/  (Ctrl-C stops)",
        a.dir.display()
    );
    server.run()?;
    Ok(())
}
