//! The heartbeat: holds the arm at its target while the client computes.
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde_json::Value;

use crate::protocol::Conn;

/// A thread that keeps the sidecar's watchdog fed while the client is busy
/// between actions, for at most `hold` after the client's last call.
pub(crate) struct Heartbeat {
    stop: Arc<AtomicBool>,
    armed: Arc<AtomicBool>,
    last_call: Arc<Mutex<Instant>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Heartbeat {
    /// Starts the thread; it sends a heartbeat every `period` while armed.
    pub(crate) fn start(conn: Arc<Mutex<Conn>>, period: Duration, hold: Duration) -> Heartbeat {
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
                match c.request("heartbeat", Value::Null) {
                    Ok(v) if v.get("mode").and_then(Value::as_str) == Some("position") => {}
                    // Damping, emergency or a lost sidecar: stop; the next call reports it.
                    _ => a.store(false, Ordering::Relaxed),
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

impl Drop for Heartbeat {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
