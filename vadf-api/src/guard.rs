//! Panic guards for dynamic plugins. A panic must not unwind from a plugin
//! library into the host (each has its own Rust runtime; the host would
//! abort), so plugin code catches panics itself and returns errors. Nothing
//! here is for plugin authors to call: [`crate::Registrar::add`] runs in the
//! library and wraps every object its factories build in [`Guarded`], whose
//! methods are compiled into the library and so use its runtime.
use std::future::Future;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::pin::pin;
use std::task::Poll;

use async_trait::async_trait;
use tch::{nn::VarStore, Tensor};

use crate::error::panic_message;
use crate::rng::Rng;
use crate::{
    BudgetRanges, ChunkPlan, ComponentState, Dataset, DemoTrace, Denoiser, EpisodeBuffer,
    EpisodeSampler, NoiseScheduler, ObsBatch, Observation, PredictionType, PreparedDenoiser,
    Result, RobotIo, RobotSpec, Scheduler, StageBelief, StageBudget, StageOracle, StageQuery,
    StageTemplate, StepOutcome, TaskContext, TimestepSampler, TrainProgress, VadfError, Vlm,
    VlmReply, VlmRequest,
};

/// Runs `f`, turning a panic into [`VadfError::Panicked`] named `plugin`.
pub fn guarded<T>(plugin: &str, f: impl FnOnce() -> Result<T>) -> Result<T> {
    catch_unwind(AssertUnwindSafe(f)).unwrap_or_else(|p| {
        Err(VadfError::Panicked {
            plugin: plugin.to_string(),
            message: panic_message(&*p),
        })
    })
}

/// A plugin object whose every trait method catches its panics: those that
/// return a `Result` return [`VadfError::Panicked`] naming the plugin and the
/// method; a robot is safe-stopped after a panic in a method that may move
/// it; the few methods that cannot return an error end the process with the
/// message (what a panic unwinding into the host would do, without the message).
pub struct Guarded<T: ?Sized> {
    label: String,
    inner: Box<T>,
}

impl<T: ?Sized> Guarded<T> {
    /// Wraps `inner`; `label` (kind, name, library) starts every message.
    pub fn new(label: String, inner: Box<T>) -> Self {
        Guarded { label, inner }
    }
}

fn panicked(label: &str, method: &str, message: String) -> VadfError {
    VadfError::Panicked {
        plugin: format!("{label} in `{method}`"),
        message,
    }
}

/// For methods returning a `Result`.
fn fallible<I, T>(
    label: &str,
    method: &str,
    inner: I,
    f: impl FnOnce(I) -> Result<T>,
) -> Result<T> {
    catch_unwind(AssertUnwindSafe(|| f(inner)))
        .unwrap_or_else(|p| Err(panicked(label, method, panic_message(&*p))))
}

/// For methods with no error to return.
fn infallible<I, T>(label: &str, method: &str, inner: I, f: impl FnOnce(I) -> T) -> T {
    catch_unwind(AssertUnwindSafe(|| f(inner))).unwrap_or_else(|p| {
        eprintln!(
            "vadf: {}; `{method}` cannot return an error, so the process stops here",
            panicked(label, method, panic_message(&*p))
        );
        std::process::abort()
    })
}

/// For a robot's methods that may move it: after a panic, `safe_stop` is
/// called (guarded too) and the error says how that went.
fn stop_on_panic<T>(
    label: &str,
    method: &str,
    robot: &mut Box<dyn RobotIo>,
    f: impl FnOnce(&mut Box<dyn RobotIo>) -> Result<T>,
) -> Result<T> {
    let payload = match catch_unwind(AssertUnwindSafe(|| f(&mut *robot))) {
        Ok(r) => return r,
        Err(p) => p,
    };
    let stop = match catch_unwind(AssertUnwindSafe(|| robot.safe_stop())) {
        Ok(Ok(())) => "the robot was safe-stopped (safe_stop returned Ok)".to_string(),
        Ok(Err(e)) => format!("safe_stop was called after it and failed: {e}"),
        Err(p) => format!(
            "safe_stop was called after it and panicked too: {}",
            panic_message(&*p)
        ),
    };
    let message = format!("{}; {stop}", panic_message(&*payload));
    Err(panicked(label, method, message))
}

/// For `save_state`: the JSON leaves as text, in a [`serde_json::Value::String`].
/// A live map must not cross: with `preserve_order` its hasher is seeded from a
/// static that each copy of foldhash has its own of, so the other side's
/// lookups would miss. The host stores the string as it is; `load_state` gets it back.
fn state_out<I>(
    label: &str,
    method: &str,
    inner: I,
    f: impl FnOnce(I) -> Result<ComponentState>,
) -> Result<ComponentState> {
    fallible(label, method, inner, |inner| {
        let state = f(inner)?;
        Ok(ComponentState {
            json: serde_json::Value::String(state.json.to_string()),
            tensors: state.tensors,
        })
    })
}

/// For `load_state`: parses the text `state_out` made into this side's JSON.
fn state_in(label: &str, state: &ComponentState) -> Result<ComponentState> {
    let serde_json::Value::String(text) = &state.json else {
        return Err(VadfError::invalid(
            format!("state for {label}"),
            "a dynamic plugin's state crosses as JSON text (what its save_state returned)",
        ));
    };
    let json = serde_json::from_str(text)
        .map_err(|e| VadfError::invalid(format!("state for {label}"), e.to_string()))?;
    Ok(ComponentState {
        json,
        tensors: state
            .tensors
            .iter()
            .map(|(n, t)| (n.clone(), t.shallow_clone()))
            .collect(),
    })
}

/// For async methods: the call that makes the future, and every poll of it.
async fn future<I, T, F: Future<Output = Result<T>>>(
    label: &str,
    method: &str,
    inner: I,
    call: impl FnOnce(I) -> F,
) -> Result<T> {
    let fut = match catch_unwind(AssertUnwindSafe(|| call(inner))) {
        Ok(f) => f,
        Err(p) => return Err(panicked(label, method, panic_message(&*p))),
    };
    let mut fut = pin!(fut);
    std::future::poll_fn(|cx| {
        catch_unwind(AssertUnwindSafe(|| fut.as_mut().poll(cx)))
            .unwrap_or_else(|p| Poll::Ready(Err(panicked(label, method, panic_message(&*p)))))
    })
    .await
}

/// `impl Trait for Guarded<dyn Trait>` forwarding each listed method through
/// the named guard. List every method of the trait, defaulted ones too
/// (otherwise the default would run instead of the plugin's own).
macro_rules! guard_impls {
    ($($tr:ident { $($methods:tt)* })*) => {
        $(impl $tr for Guarded<dyn $tr> {
            guard_impls!(@methods $($methods)*);
        })*
    };
    (@methods) => {};
    (@methods state_in fn $m:ident(&mut self, $a:ident: &ComponentState) -> Result<()>; $($rest:tt)*) => {
        fn $m(&mut self, $a: &ComponentState) -> Result<()> {
            let Guarded { label, inner } = self;
            let label: &str = label;
            fallible(label, stringify!($m), inner, |inner| inner.$m(&state_in(label, $a)?))
        }
        guard_impls!(@methods $($rest)*);
    };
    (@methods prepared fn $m:ident(&self $(, $a:ident: $t:ty)*) -> $ret:ty; $($rest:tt)*) => {
        fn $m(&self $(, $a: $t)*) -> $ret {
            let inner = fallible(&self.label, stringify!($m), &self.inner, |inner| inner.$m($($a),*))?;
            Ok(Box::new(Guarded::new(self.label.clone(), inner)))
        }
        guard_impls!(@methods $($rest)*);
    };
    (@methods $guard:ident fn $m:ident(&self $(, $a:ident: $t:ty)*) -> $ret:ty; $($rest:tt)*) => {
        fn $m(&self $(, $a: $t)*) -> $ret {
            $guard(&self.label, stringify!($m), &self.inner, |inner| inner.$m($($a),*))
        }
        guard_impls!(@methods $($rest)*);
    };
    (@methods $guard:ident fn $m:ident(&mut self $(, $a:ident: $t:ty)*) -> $ret:ty; $($rest:tt)*) => {
        fn $m(&mut self $(, $a: $t)*) -> $ret {
            let Guarded { label, inner } = self;
            $guard(label, stringify!($m), inner, |inner| inner.$m($($a),*))
        }
        guard_impls!(@methods $($rest)*);
    };
}

/// What a plugin's [`Denoiser::prepare`] returns, guarded as the plugin.
impl PreparedDenoiser for Guarded<dyn PreparedDenoiser + '_> {
    fn predict(&self, sample: &Tensor, step: usize) -> Result<Tensor> {
        fallible(&self.label, "prepare(..).predict", &self.inner, |inner| {
            inner.predict(sample, step)
        })
    }
}

/// The same for the `#[async_trait]` traits, in one expansion (`async_trait`
/// must see every method). Argument types go in brackets, passed on as plain
/// tokens: `async_trait` must see their `&` to give them the trait's lifetimes.
macro_rules! guard_async_impls {
    ($($tr:ident {
        $(infallible fn $s:ident(&self) -> $sret:ty;)*
        $(async fn $m:ident(&self $(, $a:ident: [$($t:tt)*])*) -> $ret:ty;)*
    })*) => {
        $(#[async_trait] impl $tr for Guarded<dyn $tr> {
            $(fn $s(&self) -> $sret {
                infallible(&self.label, stringify!($s), &self.inner, |inner| inner.$s())
            })*
            $(async fn $m(&self $(, $a: $($t)*)*) -> $ret {
                future(&self.label, stringify!($m), &self.inner, |inner| inner.$m($($a),*)).await
            })*
        })*
    };
}

guard_impls! {
    Denoiser {
        infallible fn var_store(&self) -> &VarStore;
        infallible fn var_store_mut(&mut self) -> &mut VarStore;
        fallible fn encode(&self, obs: &ObsBatch, train: bool) -> Result<Tensor>;
        fallible fn predict(
            &self, sample: &Tensor, timesteps: &Tensor, cond: &Tensor, train: bool
        ) -> Result<Tensor>;
        prepared fn prepare(
            &self, cond: &Tensor, timesteps: &[i64]
        ) -> Result<Box<dyn PreparedDenoiser + '_>>;
    }
    NoiseScheduler {
        infallible fn num_train_timesteps(&self) -> usize;
        infallible fn prediction_type(&self) -> PredictionType;
        infallible fn betas(&self) -> &[f64];
        infallible fn alphas_cumprod(&self) -> &[f64];
        fallible fn add_noise(
            &self, original: &Tensor, noise: &Tensor, timesteps: &Tensor
        ) -> Result<Tensor>;
        fallible fn timesteps(&self, n_denoise_steps: usize) -> Result<Vec<i64>>;
        fallible fn step(
            &self,
            model_output: &Tensor,
            timestep: i64,
            sample: &Tensor,
            n_denoise_steps: usize,
            variance_noise: Option<&Tensor>
        ) -> Result<Tensor>;
        infallible fn needs_variance_noise(&self) -> bool;
    }
    TimestepSampler {
        fallible fn sample(&mut self, batch_size: usize, rng: &mut Rng) -> Result<Vec<i64>>;
        infallible fn loss_weights(&self, timesteps: &[i64]) -> Vec<f32>;
        fallible fn update(
            &mut self, timesteps: &[i64], losses: &[f32], progress: TrainProgress
        ) -> Result<()>;
        infallible fn distribution(&self) -> Vec<f32>;
        state_out fn save_state(&self) -> Result<ComponentState>;
        state_in fn load_state(&mut self, state: &ComponentState) -> Result<()>;
    }
    EpisodeSampler {
        fallible fn init(&mut self, windows_per_episode: &[usize]) -> Result<()>;
        fallible fn sample(&mut self, batch_size: usize, rng: &mut Rng) -> Result<Vec<usize>>;
        fallible fn update(
            &mut self,
            episodes: &[usize],
            timesteps: &[i64],
            losses: &[f32],
            progress: TrainProgress
        ) -> Result<()>;
        infallible fn weights(&self) -> Vec<f32>;
        state_out fn save_state(&self) -> Result<ComponentState>;
        state_in fn load_state(&mut self, state: &ComponentState) -> Result<()>;
    }
    Scheduler {
        fallible fn reset(&mut self, seed: u64) -> Result<()>;
        fallible fn observe(&mut self, step: usize, obs: &Observation) -> Result<()>;
        fallible fn plan(&mut self, step: usize) -> Result<ChunkPlan>;
    }
    RobotIo {
        infallible fn spec(&self) -> &RobotSpec;
        stop_on_panic fn reset(&mut self, seed: u64) -> Result<Observation>;
        stop_on_panic fn act(&mut self, action: &[f32]) -> Result<StepOutcome>;
        fallible fn safe_stop(&mut self) -> Result<()>;
    }
    Dataset {
        infallible fn describe(&self) -> String;
        fallible fn load(&self) -> Result<EpisodeBuffer>;
        infallible fn demo(&self, buffer: &EpisodeBuffer, episode: usize) -> DemoTrace;
    }
}

guard_async_impls! {
    Vlm {
        infallible fn describe(&self) -> String;
        async fn chat(&self, request: [&VlmRequest]) -> Result<VlmReply>;
    }
    StageOracle {
        infallible fn describe(&self) -> String;
        async fn decompose(&self, task: [&TaskContext]) -> Result<Vec<StageTemplate>>;
        async fn assign(
            &self, task: [&TaskContext], stages: [&[StageTemplate]], ranges: [&BudgetRanges]
        ) -> Result<Vec<StageBudget>>;
        async fn classify(
            &self, stages: [&[StageTemplate]], query: [&StageQuery], top_k: [usize]
        ) -> Result<StageBelief>;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A robot whose `act` panics, counting `safe_stop` calls.
    struct Panicky {
        spec: RobotSpec,
        stops: std::sync::Arc<std::sync::atomic::AtomicUsize>,
    }

    impl RobotIo for Panicky {
        fn spec(&self) -> &RobotSpec {
            &self.spec
        }
        fn reset(&mut self, seed: u64) -> Result<Observation> {
            match seed {
                7 => Err(VadfError::invalid("seed", "seed 7 is refused")),
                _ => Ok(Observation::default()),
            }
        }
        fn act(&mut self, _: &[f32]) -> Result<StepOutcome> {
            panic!("act blew up")
        }
        fn safe_stop(&mut self) -> Result<()> {
            self.stops.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
            Ok(())
        }
    }

    #[test]
    fn a_panicking_act_is_an_error_and_the_robot_is_stopped() {
        let stops = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
        let spec = RobotSpec {
            name: "panicky".into(),
            state_dim: 2,
            action_dim: 2,
            control_hz: 10.0,
            action_low: vec![-1.0; 2],
            action_high: vec![1.0; 2],
            max_steps: 10,
            frame_size: None,
            physical: false,
        };
        let mut robot = Guarded::<dyn RobotIo>::new(
            "robot `panicky` (test)".into(),
            Box::new(Panicky {
                spec,
                stops: stops.clone(),
            }),
        );
        robot.reset(0).unwrap();
        let e = robot.act(&[0.0, 0.0]).unwrap_err().to_string();
        assert!(
            e.contains("robot `panicky` (test) in `act` panicked: act blew up"),
            "{e}"
        );
        assert!(e.contains("safe-stopped"), "{e}");
        assert_eq!(stops.load(std::sync::atomic::Ordering::SeqCst), 1);
        // Errors (not panics) pass through untouched.
        let e = robot.reset(7).unwrap_err().to_string();
        assert!(e.contains("seed 7 is refused"), "{e}");
        assert_eq!(stops.load(std::sync::atomic::Ordering::SeqCst), 1);
    }

    /// A sampler whose state is a map.
    #[derive(Default)]
    struct Keyed(Option<serde_json::Value>);

    impl TimestepSampler for Keyed {
        fn sample(&mut self, n: usize, _: &mut Rng) -> Result<Vec<i64>> {
            Ok(vec![0; n])
        }
        fn update(&mut self, _: &[i64], _: &[f32], _: TrainProgress) -> Result<()> {
            Ok(())
        }
        fn distribution(&self) -> Vec<f32> {
            vec![1.0]
        }
        fn save_state(&self) -> Result<ComponentState> {
            Ok(ComponentState {
                json: serde_json::json!({"b": 2, "a": [1]}),
                tensors: Vec::new(),
            })
        }
        fn load_state(&mut self, state: &ComponentState) -> Result<()> {
            self.0 = Some(state.json.clone());
            Ok(())
        }
    }

    #[test]
    fn sampler_state_crosses_as_json_text() {
        let mut s = Guarded::<dyn TimestepSampler>::new(
            "sampler `keyed` (test)".into(),
            Box::<Keyed>::default(),
        );
        let saved = s.save_state().unwrap();
        assert_eq!(
            saved.json,
            serde_json::Value::String(r#"{"b":2,"a":[1]}"#.into())
        );
        s.load_state(&saved).unwrap();
        let e = s
            .load_state(&ComponentState {
                json: serde_json::json!({"b": 2}),
                tensors: Vec::new(),
            })
            .unwrap_err()
            .to_string();
        assert!(e.contains("crosses as JSON text"), "{e}");
    }

    struct PanickyVlm;

    #[async_trait]
    impl Vlm for PanickyVlm {
        fn describe(&self) -> String {
            "panicky".into()
        }
        async fn chat(&self, _: &VlmRequest) -> Result<VlmReply> {
            std::future::ready(()).await;
            panic!("chat blew up while polled")
        }
    }

    #[test]
    fn a_panicking_chat_future_is_an_error() {
        let vlm = Guarded::<dyn Vlm>::new("vlm `panicky` (test)".into(), Box::new(PanickyVlm));
        let request = VlmRequest {
            system: None,
            parts: Vec::new(),
            decoding: Default::default(),
        };
        let mut fut = vlm.chat(&request);
        let mut cx = std::task::Context::from_waker(std::task::Waker::noop());
        let Poll::Ready(r) = fut.as_mut().poll(&mut cx) else {
            panic!("the guarded future should finish on its first poll")
        };
        let e = r.unwrap_err().to_string();
        assert!(
            e.contains("vlm `panicky` (test) in `chat` panicked: chat blew up while polled"),
            "{e}"
        );
        assert_eq!(vlm.describe(), "panicky");
    }
}
