#!/usr/bin/env python3
"""Greedy decoding of a Qwen2-VL or Qwen2.5-VL model directory with Hugging Face
`transformers` (f32, CPU): the reference the vadf-qwen-local engine test
compares mistral.rs against, token for token.

    python3 tools/qwen2vl_reference.py MODEL_DIR --user TEXT [--system TEXT]
        [--image PNG ...] [--max-new-tokens 16]

`--user` carries one `<|vision_start|><|image_pad|><|vision_end|>` per
`--image`, in order (what vadf-qwen-local sends); the images are used as
given (the processor's smart resize keeps sizes that are multiples of 28).
Prints one JSON object: prompt_tokens, completion_ids,
text (the completion decoded without special tokens) and min_logit_gap (the
smallest margin of a greedy choice over the runner-up: a test comparing
another engine's tokens needs it well above float rounding).

Does what `Qwen2VLProcessor` does for images (chat template, PIL image
processor, each `<|image_pad|>` expanded to the image's merged patch count,
`mm_token_type_ids`) without the processor class itself, which insists on
torchvision for videos.
"""
import argparse
import json

import torch
from PIL import Image
from transformers import (
    AutoConfig,
    AutoTokenizer,
    Qwen2_5_VLForConditionalGeneration,
    Qwen2VLForConditionalGeneration,
)
from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import (
    Qwen2VLImageProcessorPil,
)

IMAGE_PAD = "<|image_pad|>"


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("model_dir")
    ap.add_argument("--user", required=True)
    ap.add_argument("--system")
    ap.add_argument("--image", action="append", default=[])
    ap.add_argument("--max-new-tokens", type=int, default=16)
    args = ap.parse_args()

    tokenizer = AutoTokenizer.from_pretrained(args.model_dir)
    image_processor = Qwen2VLImageProcessorPil.from_pretrained(args.model_dir)
    arch = AutoConfig.from_pretrained(args.model_dir).architectures[0]
    model_cls = {
        "Qwen2VLForConditionalGeneration": Qwen2VLForConditionalGeneration,
        "Qwen2_5_VLForConditionalGeneration": Qwen2_5_VLForConditionalGeneration,
    }[arch]
    model = model_cls.from_pretrained(args.model_dir, dtype=torch.float32).eval()
    messages = []
    if args.system is not None:
        messages.append({"role": "system", "content": args.system})
    messages.append({"role": "user", "content": args.user})
    text = tokenizer.apply_chat_template(
        messages, tokenize=False, add_generation_prompt=True
    )
    if text.count(IMAGE_PAD) != len(args.image):
        raise SystemExit(
            f"--user has {text.count(IMAGE_PAD)} image placeholders for {len(args.image)} --image"
        )
    inputs = {}
    if args.image:
        images = [Image.open(p).convert("RGB") for p in args.image]
        vision = image_processor(images=images, return_tensors="pt")
        merge = image_processor.merge_size**2
        parts = text.split(IMAGE_PAD)
        text = parts[0]
        for thw, rest in zip(vision["image_grid_thw"], parts[1:]):
            text += IMAGE_PAD * (int(thw.prod()) // merge) + rest
        inputs.update(vision)
    inputs.update(tokenizer([text], return_tensors="pt"))
    # Which tokens are image tokens (1; text 0): the processor returns this
    # and the model needs it for M-RoPE's 3-D positions of the images.
    image_token_id = tokenizer.convert_tokens_to_ids(IMAGE_PAD)
    inputs["mm_token_type_ids"] = (inputs["input_ids"] == image_token_id).int()
    with torch.no_grad():
        out = model.generate(
            **inputs,
            max_new_tokens=args.max_new_tokens,
            do_sample=False,
            temperature=None,
            top_p=None,
            top_k=None,
            output_scores=True,
            return_dict_in_generate=True,
        )
    prompt_len = inputs["input_ids"].shape[1]
    completion = out.sequences[0, prompt_len:].tolist()
    top2 = [s[0].topk(2).values for s in out.scores]
    gaps = [float(t[0] - t[1]) for t in top2]
    print(
        json.dumps(
            {
                "prompt_tokens": prompt_len,
                "completion_ids": completion,
                "text": tokenizer.decode(completion, skip_special_tokens=True),
                "min_logit_gap": min(gaps),
            }
        )
    )


if __name__ == "__main__":
    main()
