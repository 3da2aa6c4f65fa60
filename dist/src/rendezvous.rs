//! Where and how the ranks meet: torchrun's environment variables.
use std::time::Duration;

use crate::{DistError, Result};

/// One process's place in the group and where the group meets.
#[derive(Debug, Clone, PartialEq)]
pub struct Rendezvous {
    /// This process's rank, `0..world_size`.
    pub rank: usize,
    /// Processes in the group.
    pub world_size: usize,
    /// Rank within this machine (`LOCAL_RANK`; the rank when unset).
    pub local_rank: usize,
    /// The host of rank 0's store (`MASTER_ADDR`).
    pub master_addr: String,
    /// Its port (`MASTER_PORT`).
    pub master_port: u16,
    /// The network interface Gloo binds to (`GLOO_SOCKET_IFNAME`); none: the
    /// address of this machine's hostname, as PyTorch does.
    pub interface: Option<String>,
    /// How long to wait for the others, at start and in every collective.
    pub timeout: Duration,
    /// torchrun's agent serves the store at the master address
    /// (`TORCHELASTIC_USE_AGENT_STORE=True`): every rank connects as a client.
    pub agent_store: bool,
}

/// A port of 127.0.0.1 that nothing listens on now (for a local group's store).
pub fn free_loopback_port() -> std::io::Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port())
}

impl Rendezvous {
    /// `world_size` ranks of this machine meeting at `127.0.0.1:port` on the
    /// loopback interface (rank 0 serves the store): tests and examples.
    pub fn loopback(rank: usize, world_size: usize, port: u16, timeout: Duration) -> Self {
        Rendezvous {
            rank,
            world_size,
            local_rank: rank,
            master_addr: "127.0.0.1".into(),
            master_port: port,
            interface: Some("lo".into()),
            timeout,
            agent_store: false,
        }
    }

    /// From the environment torchrun sets, or `None` when `WORLD_SIZE` is
    /// unset (a plain single-process run). Malformed values are errors.
    pub fn from_env(timeout: Duration) -> Result<Option<Self>> {
        Self::from_vars(|k| std::env::var(k).ok(), timeout)
    }

    /// [`Rendezvous::from_env`] over any variable lookup (tests).
    pub fn from_vars(
        var: impl Fn(&str) -> Option<String>,
        timeout: Duration,
    ) -> Result<Option<Self>> {
        let Some(world) = var("WORLD_SIZE") else {
            return Ok(None);
        };
        let num = |name: &'static str, v: &str| -> Result<usize> {
            v.trim().parse().map_err(|_| DistError::Env {
                var: name,
                value: v.into(),
                why: "not a non-negative integer".into(),
            })
        };
        let need = |name: &'static str| -> Result<String> {
            var(name).ok_or(DistError::Env {
                var: name,
                value: String::new(),
                why: "unset while WORLD_SIZE is set".into(),
            })
        };
        let world_size = num("WORLD_SIZE", &world)?;
        if world_size == 0 {
            return Err(DistError::Env {
                var: "WORLD_SIZE",
                value: world,
                why: "must be at least 1".into(),
            });
        }
        let rank = num("RANK", &need("RANK")?)?;
        if rank >= world_size {
            return Err(DistError::Env {
                var: "RANK",
                value: rank.to_string(),
                why: format!("must be below WORLD_SIZE={world_size}"),
            });
        }
        let port = need("MASTER_PORT")?;
        let master_port = port.trim().parse().map_err(|_| DistError::Env {
            var: "MASTER_PORT",
            value: port.clone(),
            why: "not a port number (1..=65535)".into(),
        })?;
        let local_rank = match var("LOCAL_RANK") {
            Some(v) => num("LOCAL_RANK", &v)?,
            None => rank,
        };
        Ok(Some(Rendezvous {
            rank,
            world_size,
            local_rank,
            master_addr: need("MASTER_ADDR")?,
            master_port,
            interface: var("GLOO_SOCKET_IFNAME").filter(|s| !s.is_empty()),
            timeout,
            agent_store: var("TORCHELASTIC_USE_AGENT_STORE").as_deref() == Some("True"),
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn vars<'a>(kv: &'a [(&'a str, &'a str)]) -> impl Fn(&str) -> Option<String> + 'a {
        move |k| kv.iter().find(|p| p.0 == k).map(|p| p.1.to_string())
    }

    #[test]
    fn reads_torchruns_variables_and_refuses_bad_ones() {
        let t = Duration::from_secs(5);
        assert_eq!(Rendezvous::from_vars(vars(&[]), t).unwrap(), None);
        let ok = [
            ("WORLD_SIZE", "2"),
            ("RANK", "1"),
            ("MASTER_ADDR", "127.0.0.1"),
            ("MASTER_PORT", "29500"),
            ("GLOO_SOCKET_IFNAME", "lo"),
        ];
        let r = Rendezvous::from_vars(vars(&ok), t).unwrap().unwrap();
        assert_eq!(
            (r.rank, r.world_size, r.local_rank, r.master_port),
            (1, 2, 1, 29500)
        );
        assert_eq!(r.interface.as_deref(), Some("lo"));
        assert!(!r.agent_store);
        let mut bad = ok;
        bad[1] = ("RANK", "2");
        let e = Rendezvous::from_vars(vars(&bad), t)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("RANK") && e.contains("below WORLD_SIZE=2"),
            "{e}"
        );
        bad[1] = ("RANK", "x");
        assert!(Rendezvous::from_vars(vars(&bad), t).is_err());
        let e = Rendezvous::from_vars(vars(&ok[..3]), t)
            .unwrap_err()
            .to_string();
        assert!(e.contains("MASTER_PORT") && e.contains("unset"), "{e}");
        bad = ok;
        bad[3] = ("MASTER_PORT", "70000");
        assert!(Rendezvous::from_vars(vars(&bad), t).is_err());
    }
}
