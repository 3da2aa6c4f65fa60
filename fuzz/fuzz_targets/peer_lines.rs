//! What the two JSON-lines peers send back, decoded as their clients decode
//! it: the gym worker's answers (`hello`, `make`, `reset`/`step`
//! observations, `render` frames) and the ARX5 sidecar's replies (`hello`,
//! `get_state`). The input is the peer's whole output, split into lines by
//! the same bounded reader the clients use; a sidecar `hello` sets the joint
//! count later states are checked against, as in a session. Every line must
//! decode to a checked value or an error, never a panic.
#![no_main]
use std::io::Cursor;

use libfuzzer_sys::fuzz_target;
use vadf_api::lines::read_line_limited;
use vadf_arx5::protocol::{check_hello, check_state};
use vadf_gym::{protocol as gym, GymParams};

/// Per-line cap of this run (the clients' are 1 MiB and 16 MiB).
const MAX_LINE: usize = 1 << 20;

fuzz_target!(|data: &[u8]| {
    vadf_fuzz::caught_panics_are_errors();
    let params = GymParams::new("gym_pusht/PushT-v0");
    let mut reader = Cursor::new(data);
    let mut state_dim = 5;
    let mut dof = 6;
    while let Ok(Some(line)) = read_line_limited(&mut reader, MAX_LINE, None) {
        if let Ok(v) = gym::answer("step", &line) {
            let _ = gym::hello(v.clone());
            if let Ok(spec) = gym::spec(&params, v.clone()) {
                assert_eq!(spec.action_low.len(), spec.action_dim);
                state_dim = spec.state_dim;
            }
            if let Ok(obs) = gym::observation(&v, state_dim) {
                assert_eq!(obs.state.len(), state_dim);
            }
            if let Ok(f) = gym::frame(&v) {
                assert_eq!(f.data.len() as u64, f.width as u64 * f.height as u64 * 3);
            }
            let _ = gym::step_flags(&v, params.success_key.as_deref());
        }
        if let Ok(v) = serde_json::from_slice::<serde_json::Value>(&line) {
            if let Ok(h) = check_hello("127.0.0.1:0", v.clone()) {
                dof = h.joint_dof;
            }
            if let Ok(s) = check_state("get_state", v, dof) {
                assert_eq!(s.joint_pos.len(), dof);
            }
        }
    }
});
