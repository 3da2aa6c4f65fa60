//! A c10d Gloo process group and its collectives on tch tensors.
use std::ffi::CString;
use std::os::raw::c_char;
use std::ptr::NonNull;

use tch::{Device, Tensor};

use crate::ffi;
use crate::{DistError, Rendezvous, Result};

/// Bytes per flat buffer of a bucketed collective: DDP's default bucket (25 MiB).
pub const DEFAULT_BUCKET_BYTES: usize = 25 << 20;

/// How [`ProcessGroup::all_reduce`] combines the ranks' values.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReduceOp {
    /// The sum over ranks.
    Sum,
    /// The mean over ranks (the sum divided by the world size; floating
    /// tensors only: Gloo has no average of its own).
    Avg,
}

/// One rank's membership in a group of processes (c10d `TCPStore` +
/// `ProcessGroupGloo`). Collectives must be called in the same order on
/// every rank; the group is `Send` but not `Sync` for that reason.
pub struct ProcessGroup {
    raw: NonNull<ffi::VadfPg>,
    rank: usize,
    world: usize,
    bucket_bytes: usize,
}

// SAFETY: the c10d objects are used from one thread at a time (`&mut self`
// or `&self` without `Sync`); c10d's process groups may move between threads.
unsafe impl Send for ProcessGroup {}

impl ProcessGroup {
    /// Joins the group `r` describes: rank 0 serves the store at
    /// `master_addr:master_port` (unless torchrun's agent serves it), every rank waits up to `r.timeout` for
    /// the others, then the Gloo group connects its peers.
    pub fn new(r: &Rendezvous) -> Result<Self> {
        let addr = format!("{}:{}", r.master_addr, r.master_port);
        let fail = |cause: String| DistError::Rendezvous {
            rank: r.rank,
            world: r.world_size,
            addr: addr.clone(),
            timeout_ms: r.timeout.as_millis() as u64,
            cause,
        };
        let host = CString::new(r.master_addr.as_str()).map_err(|e| fail(e.to_string()))?;
        let iface = r
            .interface
            .as_deref()
            .map(CString::new)
            .transpose()
            .map_err(|e| fail(e.to_string()))?;
        let mut err: *mut c_char = std::ptr::null_mut();
        // SAFETY: valid C strings for the call's duration; the shim catches
        // every C++ exception and reports it through `err`.
        let raw = unsafe {
            ffi::vadf_pg_new(
                host.as_ptr(),
                r.master_port,
                r.rank as i32,
                r.world_size as i32,
                r.timeout.as_millis() as i64,
                iface.as_ref().map_or(std::ptr::null(), |s| s.as_ptr()),
                i32::from(!r.agent_store),
                &mut err,
            )
        };
        match NonNull::new(raw) {
            Some(raw) => Ok(ProcessGroup {
                raw,
                rank: r.rank,
                world: r.world_size,
                bucket_bytes: DEFAULT_BUCKET_BYTES,
            }),
            // SAFETY: a null group comes with the shim's message.
            None => Err(fail(unsafe { ffi::take_error(err) })),
        }
    }

    /// This process's rank.
    pub fn rank(&self) -> usize {
        self.rank
    }

    /// Processes in the group.
    pub fn world_size(&self) -> usize {
        self.world
    }

    /// Sets the flat-buffer size of bucketed collectives.
    pub fn with_bucket_bytes(mut self, bytes: usize) -> Self {
        self.bucket_bytes = bytes.max(1);
        self
    }

    fn check(&self, op: &'static str, ts: &[Tensor]) -> Result<()> {
        for (i, t) in ts.iter().enumerate() {
            if !t.defined() {
                return Err(DistError::BadTensors {
                    op,
                    why: format!("tensor {i} is undefined (a parameter without a gradient?)"),
                });
            }
            if t.device() != Device::Cpu {
                return Err(DistError::BadTensors {
                    op,
                    why: format!(
                        "tensor {i} is on {:?}; the Gloo group takes CPU tensors",
                        t.device()
                    ),
                });
            }
        }
        Ok(())
    }

    fn status(&self, op: &'static str, code: i32, err: *mut c_char) -> Result<()> {
        if code == 0 {
            return Ok(());
        }
        Err(DistError::Collective {
            op,
            rank: self.rank,
            world: self.world,
            // SAFETY: a non-zero status comes with the shim's message.
            cause: unsafe { ffi::take_error(err) },
        })
    }

    /// Reduces `ts` in place across ranks (every rank ends with the result),
    /// in flat buckets of the group's bucket size ([`DEFAULT_BUCKET_BYTES`]
    /// unless [`ProcessGroup::with_bucket_bytes`]): one collective per bucket.
    pub fn all_reduce(&self, ts: &mut [Tensor], op: ReduceOp) -> Result<()> {
        const OP: &str = "all_reduce";
        self.check(OP, ts)?;
        if op == ReduceOp::Avg {
            if let Some(t) = ts.iter().find(|t| !t.is_floating_point()) {
                return Err(DistError::BadTensors {
                    op: OP,
                    why: format!(
                        "the average of {:?} tensors is not defined; use Sum",
                        t.kind()
                    ),
                });
            }
        }
        let raw = ffi::raw(ts);
        let mut err = std::ptr::null_mut();
        // SAFETY: `raw` points at live tensors checked above.
        let code = unsafe {
            ffi::vadf_pg_all_reduce(
                self.raw.as_ptr(),
                raw.as_ptr(),
                raw.len(),
                i32::from(op == ReduceOp::Avg),
                self.bucket_bytes,
                &mut err,
            )
        };
        self.status(OP, code, err)
    }

    /// Overwrites `ts` on every rank with rank `root`'s values.
    pub fn broadcast(&self, ts: &mut [Tensor], root: usize) -> Result<()> {
        const OP: &str = "broadcast";
        self.check(OP, ts)?;
        if root >= self.world {
            return Err(DistError::BadTensors {
                op: OP,
                why: format!("root {root} is not a rank of a group of {}", self.world),
            });
        }
        let raw = ffi::raw(ts);
        let mut err = std::ptr::null_mut();
        // SAFETY: as in all_reduce.
        let code = unsafe {
            ffi::vadf_pg_broadcast(
                self.raw.as_ptr(),
                raw.as_ptr(),
                raw.len(),
                root as i32,
                self.bucket_bytes,
                &mut err,
            )
        };
        self.status(OP, code, err)
    }

    /// Returns when every rank has called it.
    pub fn barrier(&self) -> Result<()> {
        let mut err = std::ptr::null_mut();
        // SAFETY: a live group.
        let code = unsafe { ffi::vadf_pg_barrier(self.raw.as_ptr(), &mut err) };
        self.status("barrier", code, err)
    }

    /// Every rank's `t`, in rank order (same shape and kind on every rank).
    pub fn all_gather(&self, t: &Tensor) -> Result<Vec<Tensor>> {
        const OP: &str = "all_gather";
        let input = t.contiguous();
        self.check(OP, std::slice::from_ref(&input))?;
        let out: Vec<Tensor> = (0..self.world).map(|_| input.empty_like()).collect();
        let raw = ffi::raw(&out);
        let mut err = std::ptr::null_mut();
        // SAFETY: `input` and `out` (world tensors of its shape) are live.
        let code = unsafe {
            ffi::vadf_pg_all_gather(self.raw.as_ptr(), input.as_ptr(), raw.as_ptr(), &mut err)
        };
        self.status(OP, code, err)?;
        Ok(out)
    }
}

impl Drop for ProcessGroup {
    fn drop(&mut self) {
        // SAFETY: created by vadf_pg_new, freed once.
        unsafe { ffi::vadf_pg_free(self.raw.as_ptr()) }
    }
}
