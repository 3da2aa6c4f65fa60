//! The crate's error enum.
use vadf_api::VadfError;

/// Everything that goes wrong talking to the ARX5 sidecar or a camera.
#[derive(Debug, thiserror::Error)]
pub enum Arx5Error {
    /// The sidecar process could not be started at all.
    #[error("cannot start the sidecar `{command}`: {source}; set `python` to an interpreter with arx5-interface installed")]
    Spawn {
        /// The command line.
        command: String,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// The sidecar exited (or never announced its port) during start-up.
    #[error("the sidecar did not start: {detail}; its last output:\n{output}")]
    StartFailed {
        /// What happened.
        detail: String,
        /// The sidecar's last lines of stderr.
        output: String,
    },
    /// No TCP connection to the sidecar.
    #[error("cannot connect to the sidecar at {addr}: {source}; is it running (`connect` names a running sidecar)?")]
    Connect {
        /// Address tried.
        addr: String,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// Client and sidecar speak different protocol versions.
    #[error("protocol version mismatch with the sidecar at {addr}: this client (vadf-arx5 {crate_version}) speaks protocol {client}, the sidecar {sidecar}; run the sidecar shipped with this crate (plugins/arx5/sidecar/arx5_sidecar.py)")]
    VersionMismatch {
        /// Address of the sidecar.
        addr: String,
        /// This client's protocol version.
        client: u32,
        /// What the sidecar said about its version.
        sidecar: String,
        /// This crate's version.
        crate_version: &'static str,
    },
    /// The connection broke or the sidecar stopped answering (killed, hung).
    #[error("lost the sidecar at {addr} during `{op}`: {detail}; the arm is not commanded any more (the sidecar's watchdog or the SDK puts it into damping); restart the sidecar and reset")]
    Lost {
        /// Address of the sidecar.
        addr: String,
        /// The request in flight.
        op: String,
        /// What happened (closed, timed out...).
        detail: String,
    },
    /// The sidecar refused a request.
    #[error("the sidecar refused `{op}` ({code}): {message}")]
    Refused {
        /// The request.
        op: String,
        /// Machine-readable code from the sidecar.
        code: String,
        /// The sidecar's message.
        message: String,
    },
    /// The arm is in damping (watchdog, disconnect, explicit stop) and ignores commands.
    #[error("the arm is in damping ({reason}); it does not follow commands until `reset`")]
    Damping {
        /// Why the sidecar damped the arm.
        reason: String,
    },
    /// The emergency state (the SDK's, or a failed sidecar watchdog): never retried.
    #[error("the arm is in the emergency state ({reason}); not retried: check the arm, then power-cycle it and restart the sidecar")]
    Emergency {
        /// What the sidecar reported.
        reason: String,
    },
    /// The sidecar's watchdog stopped checking: never retried.
    #[error("the sidecar's watchdog has not checked the arm for {age_ms:.0} ms (limit {limit_ms:.0} ms): nothing would damp a silent client, so the arm was put into damping; not retried: restart the sidecar")]
    WatchdogStale {
        /// Age of the watchdog's last check, ms.
        age_ms: f64,
        /// The watchdog deadline it was held to, ms.
        limit_ms: f64,
    },
    /// The sidecar's reply could not be understood.
    #[error("bad reply from the sidecar to `{op}`: {detail}")]
    BadReply {
        /// The request.
        op: String,
        /// What was wrong.
        detail: String,
    },
    /// A camera source failed.
    #[error("camera {source_name}: {message}")]
    Camera {
        /// Which source (device path or replay folder).
        source_name: String,
        /// What went wrong and how to fix it.
        message: String,
    },
}

impl From<Arx5Error> for VadfError {
    fn from(e: Arx5Error) -> Self {
        VadfError::plugin("vadf-arx5", e)
    }
}

/// Turns a failed reply check (`Err(what was wrong)`) into the error for the
/// reply to `op`.
pub(crate) fn bad_reply(op: &str, c: Result<(), String>) -> Result<(), Arx5Error> {
    c.map_err(|detail| reply_error(op, detail))
}

/// The error for a reply to `op` that is not what the protocol promises.
pub(crate) fn reply_error(op: &str, detail: String) -> Arx5Error {
    Arx5Error::BadReply {
        op: op.into(),
        detail: format!("{detail}; the sidecar is broken or not the one shipped with this crate"),
    }
}
