//! The worker's answers decoded by `vadf_gym::protocol`, on lines a broken or
//! hostile worker could send (the fuzz target `peer_lines` runs the same
//! functions on generated lines; each case here was a defect before).
use serde_json::json;
use vadf_gym::protocol::{answer, frame, observation, spec, step_flags};
use vadf_gym::GymParams;

fn err<T: std::fmt::Debug>(r: Result<T, vadf_gym::GymError>) -> String {
    r.unwrap_err().to_string()
}

#[test]
fn a_frame_size_past_u32_is_an_error_not_a_truncated_frame() {
    // 2^32 + 1 was cast with `as u32` to 1: a 1-pixel frame from 3 bytes.
    let v = json!({"width": 4294967297u64, "height": 1, "rgb": "AAAA"});
    assert!(err(frame(&v)).contains("`width` is not a pixel count"));
    let v = json!({"width": 1, "height": 1, "rgb": "AAAA"});
    assert_eq!(frame(&v).unwrap().data, vec![0, 0, 0]);
}

#[test]
fn a_frame_whose_data_is_far_larger_than_its_size_is_refused_before_decoding() {
    let v = json!({"width": 1, "height": 1, "rgb": "A".repeat(4000)});
    assert!(err(frame(&v)).contains("base64 characters for a 1x1 frame"));
    let v = json!({"width": 2, "height": 1, "rgb": "AAAA"});
    assert!(err(frame(&v)).contains("render:"), "3 bytes for 2 pixels");
}

#[test]
fn make_answers_with_bounds_that_do_not_match_the_action_space_are_refused() {
    let p = GymParams::new("x/Y-v0");
    let make = |low: usize, fps: f64| {
        json!({"obs_dim": 3, "action_dim": 2, "action_low": vec![0.0; low],
               "action_high": [1.0, 1.0], "max_episode_steps": 0, "render_fps": fps})
    };
    assert!(err(spec(&p, make(1, 10.0))).contains("2 dimensions but 1 low"));
    assert!(err(spec(&p, make(2, 0.0))).contains("render_fps 0 is not a positive rate"));
    let s = spec(&p, make(2, 10.0)).unwrap();
    assert_eq!(
        (s.state_dim, s.action_dim, s.max_steps),
        (3, 2, 1),
        "max_steps 0 → 1"
    );
}

#[test]
fn observations_and_answers_say_what_is_wrong() {
    assert!(err(observation(&json!({"obs": [1.0]}), 2))
        .contains("1 values, the env's space declares 2"));
    assert!(err(observation(&json!({"obs": [1.0, "x"]}), 2)).contains("non-number"));
    let o = observation(&json!({"obs": [1.0, null]}), 2).unwrap();
    assert!(o.state[1].is_nan());
    assert!(err(answer("step", b"{\"nope\": 1}")).contains("neither `ok` nor `error`"));
    assert!(err(answer("step", b"\xff\xfe")).contains("is not JSON"));
    assert!(err(answer("reset", br#"{"error": "boom"}"#)).contains("`reset` failed: boom"));
    let f = step_flags(
        &json!({"terminated": 1, "truncated": true, "info": {"ok": true}}),
        Some("ok"),
    );
    assert!(f.ended && f.success && f.reward.is_nan());
}
