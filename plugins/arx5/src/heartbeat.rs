//! The heartbeat: holds the arm at its target while the client computes.
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde_json::{json, Value};

use crate::protocol::Conn;

/// A thread that keeps the sidecar's watchdog fed while the client is busy
/// between actions, for at most `hold` after the client's last call. It
/// checks the watchdog's own heartbeat too: a stale one damps the arm.
pub(crate) struct Heartbeat {
    stop: Arc<AtomicBool>,
    armed: Arc<AtomicBool>,
    last_call: Arc<Mutex<Instant>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Heartbeat {
    /// Starts the thread; it sends a heartbeat every `period` while armed
    /// and damps the arm when the sidecar's watchdog is older than `stale_ms`.
    pub(crate) fn start(
        conn: Arc<Mutex<Conn>>,
        period: Duration,
        hold: Duration,
        stale_ms: f64,
    ) -> Heartbeat {
        let stop = Arc::new(AtomicBool::new(false));
        let armed = Arc::new(AtomicBool::new(false));
        let last_call = Arc::new(Mutex::new(Instant::now()));
        let (s, a, l) = (stop.clone(), armed.clone(), last_call.clone());
        let thread = std::thread::spawn(move || {
            while !s.load(Ordering::Relaxed) {
                std::thread::sleep(period);
                if !a.load(Ordering::Relaxed) {
                    continue;
                }
                let idle = l.lock().unwrap_or_else(|p| p.into_inner()).elapsed();
                if idle > hold {
                    // The client stopped calling: let the watchdog damp the arm.
                    continue;
                }
                let mut c = conn.lock().unwrap_or_else(|p| p.into_inner());
                if !beat(&mut c, stale_ms) {
                    a.store(false, Ordering::Relaxed);
                }
            }
        });
        Heartbeat {
            stop,
            armed,
            last_call,
            thread: Some(thread),
        }
    }

    /// Records a client call (the hold time starts again).
    pub(crate) fn touch(&self) {
        *self.last_call.lock().unwrap_or_else(|p| p.into_inner()) = Instant::now();
    }

    /// Starts (`true`) or stops holding the arm.
    pub(crate) fn arm(&self, on: bool) {
        self.touch();
        self.armed.store(on, Ordering::Relaxed);
    }
}

/// One heartbeat; false when the arm is not holding any more (damping,
/// emergency, a lost sidecar, or a stale watchdog, which it damps): the
/// client's next call reports why.
fn beat(c: &mut Conn, stale_ms: f64) -> bool {
    let Ok(v) = c.request("heartbeat", Value::Null) else {
        return false;
    };
    let age = v.get("watchdog_age_ms").and_then(Value::as_f64);
    if !age.is_some_and(|a| a.is_finite() && (0.0..=stale_ms).contains(&a)) {
        let reason = format!(
            "client heartbeat: the sidecar's watchdog heartbeat is stale ({age:?} ms, limit {stale_ms} ms)"
        );
        tracing::error!("arx5: {reason}; damping the arm");
        let _ = c.request("damping", json!({ "reason": reason }));
        return false;
    }
    v.get("mode").and_then(Value::as_str) == Some("position")
}

impl Drop for Heartbeat {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
