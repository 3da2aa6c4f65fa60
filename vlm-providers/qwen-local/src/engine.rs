//! The mistral.rs engine: loading (once per process per model and options),
//! requests, replies.
use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::{Arc, Mutex, OnceLock};
use std::time::Instant;

use either::Either;
use image::DynamicImage;
use indexmap::IndexMap;
use mistralrs::core::{RequestMessage, TokenSource};
use mistralrs::{
    Constraint, CustomLogitsProcessor, IsqType, MessageContent, ModelDType, MultimodalLoaderType,
    MultimodalModelBuilder, RequestLike, SamplingParams, Tool, ToolChoice, WebSearchOptions,
};
use vadf_api::{async_trait, Decoding, Result, TokenUsage, Vlm, VlmReply, VlmRequest};

use crate::model_dir::{self, gib, Arch, ModelDir};
use crate::{prompt, DTypeChoice, DeviceChoice, QwenLocalError, QwenLocalParams};

// The engine needs mistral.rs 0.8.1 with patches/mistralrs-core-0.8.1.patch:
// on the crates.io source every Qwen2-VL / Qwen2.5-VL decode step fails
// (mistral.rs#1786). A build that stops here ("cannot find value
// `VADF_QWEN_ROPE_INDEX_PATCH`") used that source: build through
// scripts/qwen-engine.sh, which applies the patch.
const _: () = assert!(
    mistralrs::core::VADF_QWEN_ROPE_INDEX_PATCH == 2,
    "mistral.rs carries another revision of patches/mistralrs-core-0.8.1.patch: build through scripts/qwen-engine.sh"
);

/// What makes two `qwen-local` instances share one engine.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
struct EngineKey {
    dir: PathBuf,
    arch: Arch,
    device: DeviceChoice,
    dtype: DTypeChoice,
    isq: Option<String>,
}

/// One loaded model, shared by every provider built with the same
/// directory and options in this process.
pub struct SharedEngine {
    model: mistralrs::Model,
    key: EngineKey,
    device: String,
    load_seconds: f64,
    // The runtime the model was built on; kept so tasks it spawned live on.
    _runtime: tokio::runtime::Runtime,
}

impl SharedEngine {
    /// `cpu` or `cuda:N`.
    pub fn device(&self) -> &str {
        &self.device
    }
    /// Seconds the load took.
    pub fn load_seconds(&self) -> f64 {
        self.load_seconds
    }
    /// The architecture loaded.
    pub fn arch(&self) -> Arch {
        self.key.arch
    }
}

type Engines = Mutex<HashMap<EngineKey, Arc<SharedEngine>>>;

fn engines() -> &'static Engines {
    static ENGINES: OnceLock<Engines> = OnceLock::new();
    ENGINES.get_or_init(|| Mutex::new(HashMap::new()))
}

/// The engine for `params` / `dir`: loaded on first use, then shared.
/// Returns whether this call loaded it.
pub fn load_shared(
    params: &QwenLocalParams,
    dir: &ModelDir,
) -> std::result::Result<(Arc<SharedEngine>, bool), QwenLocalError> {
    let key = EngineKey {
        dir: dir.dir.clone(),
        arch: dir.arch,
        device: params.device,
        dtype: params.dtype,
        isq: params.isq.as_ref().map(|s| s.to_ascii_uppercase()),
    };
    // Held through the load: a second build of the same model waits for the
    // first instead of loading a second copy.
    let mut map = engines().lock().unwrap_or_else(|p| p.into_inner());
    if let Some(e) = map.get(&key) {
        tracing::info!(target: "vadf::vlm", "qwen-local: reusing the {} engine loaded from {} ({})", e.key.arch, e.key.dir.display(), e.device);
        return Ok((e.clone(), false));
    }
    let engine = Arc::new(load(key.clone(), dir, params.skip_memory_check)?);
    map.insert(key, engine.clone());
    Ok((engine, true))
}

fn isq_type(name: &str) -> Option<IsqType> {
    Some(match name {
        "Q4_0" => IsqType::Q4_0,
        "Q4_1" => IsqType::Q4_1,
        "Q5_0" => IsqType::Q5_0,
        "Q5_1" => IsqType::Q5_1,
        "Q8_0" => IsqType::Q8_0,
        "Q8_1" => IsqType::Q8_1,
        "Q2K" => IsqType::Q2K,
        "Q3K" => IsqType::Q3K,
        "Q4K" => IsqType::Q4K,
        "Q5K" => IsqType::Q5K,
        "Q6K" => IsqType::Q6K,
        "Q8K" => IsqType::Q8K,
        "HQQ4" => IsqType::HQQ4,
        "HQQ8" => IsqType::HQQ8,
        "F8E4M3" => IsqType::F8E4M3,
        _ => return None,
    })
}

fn is_oom(message: &str) -> bool {
    let m = message.to_ascii_lowercase();
    m.contains("out of memory")
        || m.contains("out_of_memory")
        || m.contains("outofmemory")
        || m.contains("memory allocation")
        || m.contains("cannot allocate")
        || m.contains("failed to allocate")
}

fn load(
    key: EngineKey,
    dir: &ModelDir,
    skip_memory_check: bool,
) -> std::result::Result<SharedEngine, QwenLocalError> {
    let force_cpu = key.device == DeviceChoice::Cpu;
    let device = mistralrs::best_device(force_cpu).map_err(|e| QwenLocalError::Load {
        dir: key.dir.clone(),
        message: format!("no device: {e}"),
    })?;
    if key.device == DeviceChoice::Cuda && !device.is_cuda() {
        return Err(QwenLocalError::Load {
            dir: key.dir.clone(),
            message: "device = \"cuda\" but no CUDA GPU is available; use `auto` or `cpu`".into(),
        });
    }
    let device_name = if device.is_cpu() {
        "cpu".to_string()
    } else if device.is_cuda() {
        "cuda:0".to_string()
    } else {
        format!("{:?}", device.location())
    };
    let need = model_dir::load_bytes(dir, key.dtype);
    if device.is_cpu() && !skip_memory_check {
        if let Some(avail) = model_dir::available_memory() {
            // Weights plus ~10% for activations, the KV cache and the vision tower's buffers.
            let with_margin = need + need / 10;
            if with_margin > avail {
                return Err(QwenLocalError::OutOfMemory {
                    dir: key.dir.clone(),
                    device: device_name,
                    detail: format!(
                        "the weights ({} file(s), {}) need about {} of memory and {} is available (set `skip_memory_check = true` to try anyway)",
                        dir.weights.len(),
                        gib(dir.weight_bytes),
                        gib(with_margin),
                        gib(avail)
                    ),
                });
            }
        }
    }
    let loader = match key.arch {
        Arch::Qwen2Vl => MultimodalLoaderType::Qwen2VL,
        Arch::Qwen25Vl => MultimodalLoaderType::Qwen2_5VL,
    };
    let dtype = match key.dtype {
        DTypeChoice::Auto => ModelDType::Auto,
        DTypeChoice::Bf16 => ModelDType::BF16,
        DTypeChoice::F16 => ModelDType::F16,
        DTypeChoice::F32 => ModelDType::F32,
    };
    let mut builder = MultimodalModelBuilder::new(key.dir.to_string_lossy())
        .with_loader_type(loader)
        .with_token_source(TokenSource::None)
        .with_dtype(dtype);
    if force_cpu {
        builder = builder.with_force_cpu();
    }
    if let Some(q) = &key.isq {
        let t = isq_type(q).ok_or_else(|| QwenLocalError::Load {
            dir: key.dir.clone(),
            message: format!("unknown isq type {q}"),
        })?;
        builder = builder.with_isq(t);
    }
    tracing::info!(
        target: "vadf::vlm",
        "qwen-local: loading {} from {} on {device_name} (dtype {:?}, isq {:?}, weights {})",
        key.arch,
        key.dir.display(),
        key.dtype,
        key.isq,
        gib(dir.weight_bytes)
    );
    let t0 = Instant::now();
    // mistral.rs builds synchronously inside an async fn and may block; run
    // it on a thread of its own with its own runtime, so this works from
    // plain code and from inside any caller's runtime alike. A panic in the
    // loader comes back as an error instead of taking the process down.
    let dir_for_err = key.dir.clone();
    let joined = std::thread::Builder::new()
        .name("qwen-local-load".into())
        .spawn(move || {
            let rt = tokio::runtime::Builder::new_multi_thread()
                .worker_threads(1)
                .thread_name("qwen-local-rt")
                .enable_all()
                .build()
                .map_err(|e| e.to_string())?;
            let model = rt.block_on(builder.build()).map_err(|e| format!("{e:#}"))?;
            Ok::<_, String>((model, rt))
        })
        .map_err(|e| QwenLocalError::Load {
            dir: dir_for_err.clone(),
            message: format!("cannot start the loader thread: {e}"),
        })?
        .join();
    let failed = |message: String| {
        if is_oom(&message) {
            QwenLocalError::OutOfMemory {
                dir: dir_for_err.clone(),
                device: device_name.clone(),
                detail: message,
            }
        } else {
            QwenLocalError::Load {
                dir: dir_for_err.clone(),
                message,
            }
        }
    };
    let (model, runtime) = match joined {
        Ok(Ok(v)) => v,
        Ok(Err(message)) => return Err(failed(message)),
        Err(payload) => {
            return Err(failed(format!(
                "the loader panicked: {}",
                vadf_api::error::panic_message(&*payload)
            )))
        }
    };
    let load_seconds = t0.elapsed().as_secs_f64();
    tracing::info!(target: "vadf::vlm", "qwen-local: {} loaded on {device_name} in {load_seconds:.1} s", key.arch);
    Ok(SharedEngine {
        model,
        key,
        device: device_name,
        load_seconds,
        _runtime: runtime,
    })
}

/// The `qwen-local` provider: a handle on the shared engine plus this
/// instance's image and request settings.
pub struct QwenLocalVlm {
    engine: Arc<SharedEngine>,
    params: QwenLocalParams,
    name: String,
}

impl QwenLocalVlm {
    /// Loads (or reuses) the engine for `params`; `dir` is what
    /// [`crate::check`] / [`model_dir::inspect`] found.
    pub fn load(params: QwenLocalParams, dir: ModelDir) -> Result<Self> {
        let (engine, _) = load_shared(&params, &dir)?;
        let name = dir
            .dir
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| dir.dir.display().to_string());
        Ok(QwenLocalVlm {
            engine,
            params,
            name,
        })
    }

    /// The shared engine (same `Arc` for every instance of one model).
    pub fn engine(&self) -> &Arc<SharedEngine> {
        &self.engine
    }
}

/// The sampling parameters for a request's decoding. mistral.rs seeds its
/// sampler once per engine; `decoding.seed` is not applied per request.
pub fn sampling(d: &Decoding) -> SamplingParams {
    let max_len = Some(d.max_tokens.max(1) as usize);
    if d.temperature <= 0.0 {
        return SamplingParams {
            max_len,
            ..SamplingParams::deterministic()
        };
    }
    SamplingParams {
        temperature: Some(d.temperature as f64),
        top_p: Some(d.top_p as f64),
        max_len,
        ..SamplingParams::neutral()
    }
}

/// One chat request in the form mistral.rs takes: the messages already
/// carry the image placeholders, so no media prefixes are added.
struct QwenRequest {
    messages: Vec<IndexMap<String, MessageContent>>,
    images: Vec<DynamicImage>,
    sampling: SamplingParams,
}

impl QwenRequest {
    fn new(p: prompt::ChatPrompt, decoding: &Decoding) -> Self {
        let msg = |role: &str, text: String| {
            IndexMap::from([
                ("role".to_string(), Either::Left(role.to_string())),
                ("content".to_string(), Either::Left(text)),
            ])
        };
        let mut messages = Vec::new();
        if let Some(s) = p.system {
            messages.push(msg("system", s));
        }
        messages.push(msg("user", p.user));
        QwenRequest {
            messages,
            images: p.images.into_iter().map(DynamicImage::ImageRgb8).collect(),
            sampling: sampling(decoding),
        }
    }
}

impl RequestLike for QwenRequest {
    fn messages_ref(&self) -> &[IndexMap<String, MessageContent>] {
        &self.messages
    }
    fn images_ref(&self) -> &[DynamicImage] {
        &self.images
    }
    fn take_messages(&mut self) -> RequestMessage {
        let messages = std::mem::take(&mut self.messages);
        if self.images.is_empty() {
            RequestMessage::Chat {
                messages,
                enable_thinking: None,
                reasoning_effort: None,
            }
        } else {
            RequestMessage::MultimodalChat {
                images: std::mem::take(&mut self.images),
                audios: Vec::new(),
                videos: Vec::new(),
                messages,
                enable_thinking: None,
                reasoning_effort: None,
            }
        }
    }
    fn take_logits_processors(&mut self) -> Option<Vec<Arc<dyn CustomLogitsProcessor>>> {
        None
    }
    fn take_adapters(&mut self) -> Option<Vec<String>> {
        None
    }
    fn return_logprobs(&self) -> bool {
        false
    }
    fn enable_search(&self) -> Option<bool> {
        None
    }
    fn take_constraint(&mut self) -> Constraint {
        Constraint::None
    }
    fn take_tools(&mut self) -> Option<(Vec<Tool>, ToolChoice)> {
        None
    }
    fn take_sampling_params(&mut self) -> SamplingParams {
        self.sampling.clone()
    }
    fn take_web_search_options(&mut self) -> Option<WebSearchOptions> {
        None
    }
}

#[async_trait]
impl Vlm for QwenLocalVlm {
    fn describe(&self) -> String {
        format!("qwen-local/{}", self.name)
    }

    async fn chat(&self, request: &VlmRequest) -> Result<VlmReply> {
        let who = self.describe();
        let p = prompt::build(request, &self.params.image, self.params.max_images, &who)?;
        let n_images = p.images.len();
        let req = QwenRequest::new(p, &request.decoding);
        let t0 = Instant::now();
        let resp = self
            .engine
            .model
            .send_chat_request(req)
            .await
            .map_err(|e| QwenLocalError::Inference(format!("{e:#}")))?;
        let secs = t0.elapsed().as_secs_f64();
        let choice = resp
            .choices
            .first()
            .ok_or_else(|| QwenLocalError::Inference("the engine returned no choice".into()))?;
        let text = choice.message.content.clone().unwrap_or_default();
        let usage = TokenUsage {
            prompt_tokens: resp.usage.prompt_tokens as u64,
            completion_tokens: resp.usage.completion_tokens as u64,
        };
        tracing::info!(
            target: "vadf::vlm",
            "{who}: {n_images} image(s), {} prompt + {} generated tokens in {secs:.2} s on {} (finish: {})",
            usage.prompt_tokens,
            usage.completion_tokens,
            self.engine.device,
            choice.finish_reason
        );
        Ok(VlmReply {
            text,
            usage: Some(usage),
        })
    }
}
