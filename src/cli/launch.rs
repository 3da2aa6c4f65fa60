//! `vadf train --nproc N`: torchrun's job for one machine, for users without
//! it at hand. Starts N copies of this command as ranks 0..N of a local
//! group (the variables torchrun sets, a free loopback port, Gloo on `lo`
//! unless `GLOO_SOCKET_IFNAME` says otherwise), waits for them, and stops the
//! others as soon as one fails, as torchrun does.
use std::process::{Child, Command};
use std::time::Duration;

use vadf_api::{Result, VadfError};

/// Runs this process's command line again as `n` local ranks and waits.
pub fn local_ranks(n: usize) -> Result<()> {
    let port = vadf_dist::free_loopback_port()
        .map_err(|e| VadfError::invalid("--nproc", format!("no free loopback port: {e}")))?;
    let exe = std::env::current_exe()
        .map_err(|e| VadfError::invalid("--nproc", format!("cannot find this executable: {e}")))?;
    let args: Vec<_> = std::env::args_os().skip(1).collect();
    let iface = std::env::var("GLOO_SOCKET_IFNAME").unwrap_or_else(|_| "lo".into());
    let mut ranks: Vec<Child> = Vec::with_capacity(n);
    for r in 0..n {
        let child = Command::new(&exe)
            .args(&args)
            .env("RANK", r.to_string())
            .env("LOCAL_RANK", r.to_string())
            .env("WORLD_SIZE", n.to_string())
            .env("MASTER_ADDR", "127.0.0.1")
            .env("MASTER_PORT", port.to_string())
            .env("GLOO_SOCKET_IFNAME", &iface)
            .env_remove("TORCHELASTIC_USE_AGENT_STORE")
            .spawn();
        match child {
            Ok(c) => ranks.push(c),
            Err(e) => {
                stop(&mut ranks);
                return Err(VadfError::invalid(
                    "--nproc",
                    format!("starting rank {r}: {e}"),
                ));
            }
        }
    }
    let mut done = vec![false; n];
    while done.iter().any(|d| !d) {
        for (r, c) in ranks.iter_mut().enumerate() {
            if done[r] {
                continue;
            }
            match c.try_wait() {
                Ok(Some(s)) if s.success() => done[r] = true,
                Ok(Some(s)) => {
                    stop(&mut ranks);
                    return Err(VadfError::invalid(
                        "distributed training",
                        format!("rank {r} of {n} exited with {s} (its error is above); the other ranks were stopped"),
                    ));
                }
                Ok(None) => {}
                Err(e) => {
                    stop(&mut ranks);
                    return Err(VadfError::invalid(
                        "--nproc",
                        format!("waiting for rank {r}: {e}"),
                    ));
                }
            }
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    Ok(())
}

/// Kills and reaps every rank still running.
fn stop(ranks: &mut [Child]) {
    for c in ranks.iter_mut() {
        if matches!(c.try_wait(), Ok(None)) {
            let _ = c.kill();
        }
        let _ = c.wait();
    }
}
