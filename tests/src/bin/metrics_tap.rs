//! `metrics_tap RUN ENDPOINT`: prints every metrics report of run RUN, one `learner <json>` or
//! `actor <json>` line each, as it arrives. The cross-host tests run it inside a network
//! namespace, where the test process itself cannot open a Zenoh session.

use proto::keys::Keys;
use proto::session::{ConnectArgs, Role};
use std::io::Write as _;
use zenoh::Wait as _;

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let (Some(run), Some(endpoint)) = (args.next(), args.next()) else {
        anyhow::bail!("usage: metrics_tap RUN ENDPOINT");
    };
    let keys = Keys::new(&run);
    let session = ConnectArgs { connect: vec![endpoint], ..Default::default() }.open(Role::Actor)?;
    let subscriber =
        session.declare_subscriber(keys.all_metrics()).wait().map_err(|e| anyhow::anyhow!("{e}"))?;
    let mut out = std::io::stdout().lock();
    while let Ok(sample) = subscriber.recv() {
        let key = sample.key_expr().as_str();
        let who = if key == keys.learner_metrics() { "learner" } else { "actor" };
        writeln!(out, "{who} {}", String::from_utf8_lossy(&sample.payload().to_bytes()))?;
        out.flush()?;
    }
    Ok(())
}
