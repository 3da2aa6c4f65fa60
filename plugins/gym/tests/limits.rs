//! The worker protocol's limits against a fake worker (plain Python, no
//! gymnasium): an answer line over the cap is an error and the worker is
//! killed, never an unbounded read; a trickled answer hits the timeout of
//! the whole answer.
use vadf_gym::{GymParams, GymRobot, MAX_REPLY_BYTES};

fn python() -> String {
    std::env::var("VADF_PYTHON").unwrap_or_else(|_| "python3".into())
}

/// A worker that answers `hello` with the Python expression `answer`
/// (written to stdout as is), then exits.
fn fake_worker(dir: &std::path::Path, answer: &str) -> GymParams {
    let script = dir.join("fake_worker.py");
    std::fs::write(
        &script,
        format!("import sys, time\nsys.stdin.readline()\n{answer}\nsys.stdout.flush()\n"),
    )
    .unwrap();
    let mut p = GymParams::new("Fake-v0");
    p.python = python();
    p.worker = Some(script);
    p.startup_timeout_s = 60.0;
    p
}

#[test]
fn an_answer_over_the_cap_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let hello = r#"{"protocol": 1, "python": "3", "gymnasium": "1", "numpy": "2", "pid": 1}"#;
    let p = fake_worker(
        dir.path(),
        &format!(
            "sys.stdout.write('{{\"ok\": {hello}, \"pad\": \"' + 'x' * {} + '\"}}\\n')",
            MAX_REPLY_BYTES
        ),
    );
    let e = GymRobot::start(p).err().expect("refused");
    let msg = e.to_string();
    assert!(
        msg.contains("answer to `hello`")
            && msg.contains(&format!("longer than {MAX_REPLY_BYTES} bytes")),
        "{msg}"
    );
}

#[test]
fn a_trickled_answer_hits_the_timeout_of_the_whole_answer() {
    let dir = tempfile::tempdir().unwrap();
    let mut p = fake_worker(
        dir.path(),
        "for c in '{\"ok\": 1}' + ' ' * 300 + '\\n':\n    sys.stdout.write(c); sys.stdout.flush(); time.sleep(0.02)",
    );
    p.startup_timeout_s = 0.5;
    let e = GymRobot::start(p).err().expect("timed out");
    assert!(e.to_string().contains("did not answer `hello`"), "{e}");
}
