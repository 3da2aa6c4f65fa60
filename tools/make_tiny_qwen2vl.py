#!/usr/bin/env python3
"""Writes a tiny, randomly initialised Qwen2-VL model directory for the
vadf-qwen-local tests (the content of its replies is noise; the loading and
inference path is the real one).

    python3 tools/make_tiny_qwen2vl.py OUT_DIR [--seed 0] [--arch qwen2_5_vl] [--init-std 0.5]

The network is built by Hugging Face `transformers`
(`Qwen2VLForConditionalGeneration`, pinned in scripts/requirements-tools.txt)
from a small config: 2 text layers of width 64 (4 heads, 2 KV heads, M-RoPE
sections [2, 3, 3]), a 2-block vision tower of width 32 with Qwen2-VL's real
patching (14-pixel patches, 2x2 merge, temporal patch 2); with `--arch
qwen2_5_vl`, `Qwen2_5_VLForConditionalGeneration` with Qwen2.5-VL's tower
(RMSNorm, SwiGLU, a windowed block then a full-attention one). `--init-std`
redraws the weight matrices with a larger spread, so that the tokens depend
on positions and images (the token-for-token test's model). The directory has
the same files, names and layout as Qwen/Qwen2-VL-7B-Instruct on the Hub:

- config.json: the Hub's flat layout (text fields at the top level,
  `vision_config`, `rope_scaling.mrope_section`, token ids), which is what
  published Qwen2-VL checkpoints carry (transformers 5 would write a nested
  `text_config` instead);
- model.safetensors: bf16 weights under the Hub's tensor names
  (`model.layers.*`, `visual.*`, `lm_head.*`; transformers 5 keeps them as
  `model.language_model.*` / `model.visual.*` in memory, renamed back here);
- tokenizer.json: a byte-level BPE (256 byte symbols plus merges learnt from
  a few lines of robot-task text, ~400 entries) with Qwen2's special tokens
  (<|endoftext|>, <|im_start|>, <|im_end|>, <|vision_start|>, <|vision_end|>,
  <|vision_pad|>, <|image_pad|>, <|video_pad|>, ...) as added tokens;
- tokenizer_config.json with Qwen2-VL-Instruct's chat template,
  chat_template.json (the processor's copy), generation_config.json and
  preprocessor_config.json (Qwen2VLImageProcessor settings).

Deterministic for a seed (torch.manual_seed; the BPE trainer is deterministic).
"""
import argparse
import json
import os

import torch
from safetensors.torch import save_file
from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
from transformers import (
    Qwen2_5_VLConfig,
    Qwen2_5_VLForConditionalGeneration,
    Qwen2VLConfig,
    Qwen2VLForConditionalGeneration,
)

# Qwen2's special tokens in Qwen's order.
SPECIAL = [
    "<|endoftext|>",
    "<|im_start|>",
    "<|im_end|>",
    "<|object_ref_start|>",
    "<|object_ref_end|>",
    "<|box_start|>",
    "<|box_end|>",
    "<|quad_start|>",
    "<|quad_end|>",
    "<|vision_start|>",
    "<|vision_end|>",
    "<|vision_pad|>",
    "<|image_pad|>",
    "<|video_pad|>",
]

# Qwen2-VL-7B-Instruct's chat template (tokenizer_config.json / chat_template.json).
CHAT_TEMPLATE = (
    "{% set image_count = namespace(value=0) %}{% set video_count = namespace(value=0) %}"
    "{% for message in messages %}{% if loop.first and message['role'] != 'system' %}"
    "<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n{% endif %}"
    "<|im_start|>{{ message['role'] }}\n{% if message['content'] is string %}"
    "{{ message['content'] }}<|im_end|>\n{% else %}{% for content in message['content'] %}"
    "{% if content['type'] == 'image' or 'image' in content or 'image_url' in content %}"
    "{% set image_count.value = image_count.value + 1 %}{% if add_vision_id %}"
    "Picture {{ image_count.value }}: {% endif %}<|vision_start|><|image_pad|><|vision_end|>"
    "{% elif content['type'] == 'video' or 'video' in content %}"
    "{% set video_count.value = video_count.value + 1 %}{% if add_vision_id %}"
    "Video {{ video_count.value }}: {% endif %}<|vision_start|><|video_pad|><|vision_end|>"
    "{% elif 'text' in content %}{{ content['text'] }}{% endif %}{% endfor %}<|im_end|>\n"
    "{% endif %}{% endfor %}{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
)

# Qwen2's pre-tokenizer split (tokenizer.json of Qwen/Qwen2-VL-7B-Instruct).
QWEN2_SPLIT = (
    r"(?i:'s|'t|'re|'ve|'m|'ll|'d)|[^\r\n\p{L}\p{N}]?\p{L}+|\p{N}| ?[^\s\p{L}\p{N}]+[\r\n]*"
    r"|\s*[\r\n]+|\s+(?!\S)|\s+"
)

CORPUS = [
    "You are a robot task planner. Decompose the task into stages.",
    "Return JSON: {\"stages\": [{\"name\": \"reach\", \"description\": \"move to the object\"}]}",
    "pick the cube, place it in the bowl, push the T block to the target",
    "approach grasp lift transport release retreat align insert",
    "Which stage is the robot in? Answer with the top 3 stage names and probabilities.",
    "The budget of each stage: n_a executed action steps, n_d denoising steps.",
]

VOCAB_SIZE_MODEL = 512  # embedding rows; the tokenizer uses fewer (as Qwen pads 151k to 152064)


def make_tokenizer():
    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.Sequence(
        [
            pre_tokenizers.Split(
                pattern=__import__("tokenizers").Regex(QWEN2_SPLIT),
                behavior="isolated",
                invert=False,
            ),
            pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False),
        ]
    )
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=400,
        min_frequency=1,
        special_tokens=[],
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tok.train_from_iterator(CORPUS * 4, trainer=trainer)
    # Special tokens after the learnt vocabulary, as in Qwen2's tokenizer.
    tok.add_special_tokens(SPECIAL)
    ids = {t: tok.token_to_id(t) for t in SPECIAL}
    assert max(ids.values()) < VOCAB_SIZE_MODEL, ids
    return tok, ids


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out_dir")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--arch",
        choices=["qwen2_vl", "qwen2_5_vl"],
        default="qwen2_vl",
        help="Qwen2-VL (default) or Qwen2.5-VL (windowed RMSNorm/SwiGLU vision tower)",
    )
    ap.add_argument(
        "--init-std",
        type=float,
        help="redraw every weight matrix from N(0, std^2); transformers' 0.02 "
        "makes attention nearly uniform, blind to positions",
    )
    args = ap.parse_args()
    out = args.out_dir
    os.makedirs(out, exist_ok=True)
    torch.manual_seed(args.seed)

    tok, ids = make_tokenizer()
    tok.save(os.path.join(out, "tokenizer.json"))

    text = dict(
        vocab_size=VOCAB_SIZE_MODEL,
        hidden_size=64,
        intermediate_size=128,
        num_hidden_layers=2,
        num_attention_heads=4,
        num_key_value_heads=2,
        hidden_act="silu",
        max_position_embeddings=4096,
        rms_norm_eps=1e-6,
        rope_theta=1000000.0,
        use_sliding_window=False,
        sliding_window=4096,
        max_window_layers=2,
        rope_scaling={"type": "mrope", "mrope_section": [2, 3, 3]},
    )
    if args.arch == "qwen2_vl":
        vision = dict(
            depth=2,
            embed_dim=32,
            hidden_size=64,
            hidden_act="quick_gelu",
            mlp_ratio=2,
            num_heads=2,
            in_channels=3,
            patch_size=14,
            spatial_merge_size=2,
            temporal_patch_size=2,
        )
        # As published for Qwen2-VL-7B-Instruct: no `hidden_act` (QuickGELU
        # is the loaders' default; transformers would write "quick_gelu").
        hub_vision = {k: v for k, v in vision.items() if k != "hidden_act"}
        config_cls, model_cls = Qwen2VLConfig, Qwen2VLForConditionalGeneration
        architecture = "Qwen2VLForConditionalGeneration"
    else:
        # Qwen2.5-VL's tower: block 0 attends within 112-pixel windows (4x4
        # merged patches), block 1 over the whole image, as 7B's 32 blocks do.
        vision = dict(
            depth=2,
            hidden_size=32,
            out_hidden_size=64,
            intermediate_size=64,
            hidden_act="silu",
            num_heads=2,
            in_channels=3,
            patch_size=14,
            spatial_merge_size=2,
            temporal_patch_size=2,
            window_size=112,
            fullatt_block_indexes=[1],
            tokens_per_second=2,
        )
        hub_vision = dict(vision)
        config_cls, model_cls = Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration
        architecture = "Qwen2_5_VLForConditionalGeneration"
    cfg = config_cls(
        text_config=dict(text, bos_token_id=ids["<|endoftext|>"], eos_token_id=ids["<|im_end|>"]),
        vision_config=dict(vision),
        image_token_id=ids["<|image_pad|>"],
        video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"],
        vision_end_token_id=ids["<|vision_end|>"],
        tie_word_embeddings=False,
    )
    model = model_cls(cfg).eval()
    if args.init_std is not None:
        with torch.no_grad():
            for p in model.parameters():
                if p.dim() >= 2:
                    p.normal_(0.0, args.init_std)
    state = {}
    for k, v in model.state_dict().items():
        if k.startswith("model.language_model."):
            k = "model." + k[len("model.language_model.") :]
        elif k.startswith("model.visual."):
            k = "visual." + k[len("model.visual.") :]
        state[k] = v.detach().to(torch.bfloat16).contiguous()
    save_file(state, os.path.join(out, "model.safetensors"), metadata={"format": "pt"})

    # The Hub's flat config.json layout.
    hub_cfg = dict(text)
    hub_cfg.update(
        architectures=[architecture],
        model_type=args.arch,
        attention_dropout=0.0,
        bos_token_id=ids["<|endoftext|>"],
        eos_token_id=ids["<|im_end|>"],
        vision_start_token_id=ids["<|vision_start|>"],
        vision_end_token_id=ids["<|vision_end|>"],
        vision_token_id=ids["<|vision_pad|>"],
        image_token_id=ids["<|image_pad|>"],
        video_token_id=ids["<|video_pad|>"],
        initializer_range=0.02,
        tie_word_embeddings=False,
        torch_dtype="bfloat16",
        use_cache=True,
        vision_config=hub_vision | dict(in_chans=3, spatial_patch_size=14),
    )
    write_json(out, "config.json", hub_cfg)
    write_json(
        out,
        "generation_config.json",
        dict(
            bos_token_id=ids["<|endoftext|>"],
            eos_token_id=[ids["<|im_end|>"], ids["<|endoftext|>"]],
            pad_token_id=ids["<|endoftext|>"],
            do_sample=True,
            temperature=0.01,
            top_k=1,
            top_p=0.001,
        ),
    )
    write_json(
        out,
        "tokenizer_config.json",
        dict(
            add_prefix_space=False,
            added_tokens_decoder={
                str(i): dict(
                    content=t,
                    lstrip=False,
                    normalized=False,
                    rstrip=False,
                    single_word=False,
                    special=True,
                )
                for t, i in ids.items()
            },
            additional_special_tokens=SPECIAL[1:],
            bos_token=None,
            chat_template=CHAT_TEMPLATE,
            clean_up_tokenization_spaces=False,
            eos_token="<|im_end|>",
            errors="replace",
            model_max_length=4096,
            pad_token="<|endoftext|>",
            padding_side="left",
            split_special_tokens=False,
            tokenizer_class="Qwen2Tokenizer",
            unk_token=None,
        ),
    )
    write_json(out, "chat_template.json", dict(chat_template=CHAT_TEMPLATE))
    write_json(
        out,
        "preprocessor_config.json",
        dict(
            min_pixels=3136,
            max_pixels=12845056,
            patch_size=14,
            temporal_patch_size=2,
            merge_size=2,
            image_mean=[0.48145466, 0.4578275, 0.40821073],
            image_std=[0.26862954, 0.26130258, 0.27577711],
            image_processor_type="Qwen2VLImageProcessor",
            processor_class="Qwen2VLProcessor",
        ),
    )
    n = sum(v.numel() for v in state.values())
    print(json.dumps({"out_dir": out, "parameters": n, "special_token_ids": ids}))


def write_json(out, name, obj):
    with open(os.path.join(out, name), "w") as f:
        json.dump(obj, f, indent=2, sort_keys=False)
        f.write("\n")


if __name__ == "__main__":
    main()
