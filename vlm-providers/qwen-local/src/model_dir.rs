//! Checks a Hugging Face model directory before anything is loaded: the
//! files Qwen2-VL / Qwen2.5-VL need, the weight shards, the architecture in
//! `config.json`, and the memory the weights take.
use std::path::{Path, PathBuf};

use serde_json::Value;

use crate::QwenLocalError;

/// The architectures this provider loads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Arch {
    /// `Qwen2VLForConditionalGeneration` / `model_type = "qwen2_vl"`.
    Qwen2Vl,
    /// `Qwen2_5_VLForConditionalGeneration` / `model_type = "qwen2_5_vl"`.
    Qwen25Vl,
}

impl Arch {
    /// The name used in configs and logs (`qwen2_vl`, `qwen2_5_vl`).
    pub fn as_str(self) -> &'static str {
        match self {
            Arch::Qwen2Vl => "qwen2_vl",
            Arch::Qwen25Vl => "qwen2_5_vl",
        }
    }

    /// Parses a config value (`qwen2_vl` / `qwen2-vl` / `qwen2vl`, `qwen2_5_vl` / ...).
    pub fn parse(s: &str) -> Option<Arch> {
        match s.to_ascii_lowercase().replace(['-', '.'], "_").as_str() {
            "qwen2_vl" | "qwen2vl" => Some(Arch::Qwen2Vl),
            "qwen2_5_vl" | "qwen2_5vl" | "qwen25_vl" | "qwen25vl" => Some(Arch::Qwen25Vl),
            _ => None,
        }
    }

    fn from_class(class: &str) -> Option<Arch> {
        match class {
            "Qwen2VLForConditionalGeneration" => Some(Arch::Qwen2Vl),
            "Qwen2_5_VLForConditionalGeneration" => Some(Arch::Qwen25Vl),
            _ => None,
        }
    }

    fn from_model_type(t: &str) -> Option<Arch> {
        match t {
            "qwen2_vl" => Some(Arch::Qwen2Vl),
            "qwen2_5_vl" => Some(Arch::Qwen25Vl),
            _ => None,
        }
    }
}

impl std::fmt::Display for Arch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// What [`inspect`] found in a model directory.
#[derive(Debug, Clone)]
pub struct ModelDir {
    /// The directory (canonicalised).
    pub dir: PathBuf,
    /// The architecture from `config.json`.
    pub arch: Arch,
    /// The weight files (`*.safetensors`).
    pub weights: Vec<PathBuf>,
    /// Their total size in bytes (what the weights take in memory at the
    /// stored dtype).
    pub weight_bytes: u64,
    /// The stored dtype from `config.json` (`torch_dtype` / `dtype`), if given.
    pub stored_dtype: Option<String>,
}

/// Files every Qwen2-VL / Qwen2.5-VL directory needs, with what they are for.
pub const REQUIRED_FILES: [(&str, &str); 3] = [
    ("config.json", "the model configuration"),
    ("tokenizer.json", "the tokenizer (a fast-tokenizer JSON)"),
    (
        "preprocessor_config.json",
        "the image processor settings (patch size, merge size, pixel bounds)",
    ),
];

/// Chat template sources, in mistral.rs's order of preference; one must exist.
pub const CHAT_TEMPLATE_FILES: [&str; 3] = [
    "chat_template.jinja",
    "tokenizer_config.json",
    "chat_template.json",
];

/// Checks `dir` and reads its architecture; every error names the file and
/// how to fix it. `arch_override` skips the architecture detection (it must
/// still be one this provider supports).
pub fn inspect(dir: &Path, arch_override: Option<Arch>) -> Result<ModelDir, QwenLocalError> {
    let meta = std::fs::metadata(dir).map_err(|e| QwenLocalError::ModelDir {
        dir: dir.to_path_buf(),
        problem: format!(
            "cannot be read ({e}); point `model_dir` at a downloaded Hugging Face model folder (e.g. Qwen2-VL-7B-Instruct)"
        ),
    })?;
    if !meta.is_dir() {
        return Err(QwenLocalError::ModelDir {
            dir: dir.to_path_buf(),
            problem:
                "is a file, not a directory; point `model_dir` at the folder holding config.json"
                    .into(),
        });
    }
    let dir = dir.canonicalize().unwrap_or_else(|_| dir.to_path_buf());
    for (file, what) in REQUIRED_FILES {
        if !dir.join(file).is_file() {
            return Err(QwenLocalError::MissingFile {
                dir: dir.clone(),
                file: file.into(),
                what: what.into(),
            });
        }
    }
    if !CHAT_TEMPLATE_FILES.iter().any(|f| dir.join(f).is_file()) {
        return Err(QwenLocalError::MissingFile {
            dir: dir.clone(),
            file: CHAT_TEMPLATE_FILES.join(" or "),
            what: "the chat template".into(),
        });
    }
    let config_path = dir.join("config.json");
    let config = read_json(&config_path)?;
    let arch = match arch_override {
        Some(a) => a,
        None => detect_arch(&config_path, &config)?,
    };
    check_config_layout(&config_path, &config)?;
    // A tokenizer_config.json without a chat template is fine only when a
    // template file sits beside it.
    let tc = dir.join("tokenizer_config.json");
    let template_file = ["chat_template.jinja", "chat_template.json"]
        .iter()
        .any(|f| dir.join(f).is_file());
    if tc.is_file() && !template_file && read_json(&tc)?.get("chat_template").is_none() {
        return Err(QwenLocalError::MissingFile {
            dir: dir.clone(),
            file: "chat_template.jinja or chat_template.json (tokenizer_config.json has no `chat_template`)".into(),
            what: "the chat template".into(),
        });
    }
    let weights = weight_files(&dir)?;
    let weight_bytes = weights
        .iter()
        .map(|w| std::fs::metadata(w).map(|m| m.len()).unwrap_or(0))
        .sum();
    let stored_dtype = config
        .get("torch_dtype")
        .or_else(|| config.get("dtype"))
        .and_then(Value::as_str)
        .map(str::to_string);
    Ok(ModelDir {
        dir,
        arch,
        weights,
        weight_bytes,
        stored_dtype,
    })
}

fn read_json(path: &Path) -> Result<Value, QwenLocalError> {
    let text = std::fs::read_to_string(path).map_err(|e| QwenLocalError::BadFile {
        path: path.to_path_buf(),
        problem: format!("cannot be read: {e}"),
    })?;
    serde_json::from_str(&text).map_err(|e| QwenLocalError::BadFile {
        path: path.to_path_buf(),
        problem: format!("is not valid JSON: {e}"),
    })
}

/// The architecture from `architectures[0]`, else `model_type`.
pub fn detect_arch(config_path: &Path, config: &Value) -> Result<Arch, QwenLocalError> {
    let classes: Vec<String> = config
        .get("architectures")
        .and_then(Value::as_array)
        .map(|a| {
            a.iter()
                .filter_map(Value::as_str)
                .map(str::to_string)
                .collect()
        })
        .unwrap_or_default();
    let model_type = config
        .get("model_type")
        .and_then(Value::as_str)
        .map(str::to_string);
    if let Some(a) = classes.iter().find_map(|c| Arch::from_class(c)) {
        return Ok(a);
    }
    if classes.is_empty() {
        if let Some(a) = model_type.as_deref().and_then(Arch::from_model_type) {
            return Ok(a);
        }
    }
    Err(QwenLocalError::UnsupportedArch {
        config: config_path.to_path_buf(),
        architectures: classes,
        model_type,
    })
}

/// mistral.rs 0.8.1 reads the Hub's flat Qwen2-VL config (text fields at
/// the top level). transformers 5 writes a nested `text_config` instead;
/// say so rather than fail later on a missing field.
fn check_config_layout(config_path: &Path, config: &Value) -> Result<(), QwenLocalError> {
    let flat = ["hidden_size", "num_hidden_layers", "vocab_size"];
    let missing: Vec<&str> = flat
        .iter()
        .copied()
        .filter(|k| config.get(*k).is_none())
        .collect();
    if missing.is_empty() {
        let Some(vision) = config.get("vision_config") else {
            return Err(QwenLocalError::BadFile {
                path: config_path.to_path_buf(),
                problem: "has no `vision_config`; this is not a vision-language checkpoint".into(),
            });
        };
        // The Hub's file leaves the vision activation out (mistral.rs then
        // uses QuickGELU); transformers' `save_pretrained` writes it as
        // "quick_gelu", a spelling mistral.rs 0.8.1 does not parse.
        if vision.get("hidden_act").and_then(Value::as_str) == Some("quick_gelu") {
            return Err(QwenLocalError::BadFile {
                path: config_path.to_path_buf(),
                problem: "has `vision_config.hidden_act = \"quick_gelu\"`, transformers' spelling, which the loader (mistral.rs 0.8.1) does not parse: remove the key (QuickGELU is the loader's default, and the config.json published with the model leaves it out) or spell it \"quickgelu\"".into(),
            });
        }
        return Ok(());
    }
    let hint = if config.get("text_config").is_some() {
        "it has the nested `text_config` layout that transformers 5 writes; the loader (mistral.rs 0.8.1) reads the Hub's flat layout: move the `text_config` fields (and `rope_parameters` as `rope_theta` + `rope_scaling`) to the top level, or use the config.json published with the model"
    } else {
        "it is not a complete Qwen2-VL config.json; use the one published with the model"
    };
    Err(QwenLocalError::BadFile {
        path: config_path.to_path_buf(),
        problem: format!("lacks top-level {}: {hint}", missing.join(", ")),
    })
}

/// The `*.safetensors` files; with a `model.safetensors.index.json`, every
/// shard it names must be present.
pub fn weight_files(dir: &Path) -> Result<Vec<PathBuf>, QwenLocalError> {
    let index_path = dir.join("model.safetensors.index.json");
    if index_path.is_file() {
        let index = read_json(&index_path)?;
        let map = index
            .get("weight_map")
            .and_then(Value::as_object)
            .ok_or_else(|| QwenLocalError::BadFile {
                path: index_path.clone(),
                problem: "has no `weight_map` object".into(),
            })?;
        let mut shards: Vec<String> = map
            .values()
            .filter_map(Value::as_str)
            .map(str::to_string)
            .collect();
        shards.sort();
        shards.dedup();
        let missing: Vec<String> = shards
            .iter()
            .filter(|s| !dir.join(s).is_file())
            .cloned()
            .collect();
        if !missing.is_empty() {
            return Err(QwenLocalError::MissingShards {
                dir: dir.to_path_buf(),
                missing,
                total: shards.len(),
            });
        }
        return Ok(shards.iter().map(|s| dir.join(s)).collect());
    }
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| QwenLocalError::ModelDir {
            dir: dir.to_path_buf(),
            problem: format!("cannot be listed: {e}"),
        })?
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| {
            p.is_file()
                && p.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(is_weight_name)
        })
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(QwenLocalError::MissingFile {
            dir: dir.to_path_buf(),
            file: "model.safetensors (or model-0000N-of-0000M.safetensors shards with model.safetensors.index.json)".into(),
            what: "the weights".into(),
        });
    }
    Ok(files)
}

/// The weight file names the loader picks up: `model.safetensors`,
/// `model-0000N-of-0000M.safetensors`, `consolidated.safetensors`.
pub fn is_weight_name(name: &str) -> bool {
    if name == "model.safetensors" || name == "consolidated.safetensors" {
        return true;
    }
    let digits = |s: &str| !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit());
    name.strip_prefix("model-")
        .and_then(|r| r.strip_suffix(".safetensors"))
        .and_then(|r| r.split_once("-of-"))
        .is_some_and(|(a, b)| digits(a) && digits(b))
}

/// Bytes the weights need in memory for the requested dtype and
/// quantisation: the stored size, doubled for an f32 load of 16-bit
/// weights; with in-situ quantisation the unquantised weights are still
/// read, so the stored size is the peak.
pub fn load_bytes(m: &ModelDir, dtype: crate::DTypeChoice) -> u64 {
    let stored_16 = m.stored_dtype.as_deref().is_none_or(|d| d.contains("16"));
    match dtype {
        crate::DTypeChoice::F32 if stored_16 => m.weight_bytes.saturating_mul(2),
        _ => m.weight_bytes,
    }
}

/// `MemAvailable` from `/proc/meminfo` in bytes (Linux); `None` elsewhere.
pub fn available_memory() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    parse_meminfo(&text)
}

/// Parses `MemAvailable:  N kB`.
pub fn parse_meminfo(text: &str) -> Option<u64> {
    text.lines()
        .find_map(|l| l.strip_prefix("MemAvailable:"))
        .and_then(|rest| rest.trim().strip_suffix("kB"))
        .and_then(|n| n.trim().parse::<u64>().ok())
        .map(|kb| kb * 1024)
}

/// Human-readable bytes (`14.2 GiB`).
pub fn gib(bytes: u64) -> String {
    format!("{:.1} GiB", bytes as f64 / (1u64 << 30) as f64)
}
