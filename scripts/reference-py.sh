#!/usr/bin/env bash
# The reference Python packages the vision fixtures are made with
# (tools/make_vision_fixtures.py), installed next to the project's torch 2.13
# without their pins, in a directory of their own outside the venv:
#   torchvision 0.28.0 (torch 2.13's) and lerobot 0.4.4, whose PyPI metadata
#   requires torch < 2.11 but whose diffusion policy (what we use of it:
#   DiffusionRgbEncoder, DiffusionPolicy) runs on 2.13; the fixture script
#   exercises exactly that and fails if it does not.
# The project venv keeps torch 2.13. The fixtures are committed; the Python
# package's LeRobot tests (python/tests/test_lerobot.py, test_examples.py) run
# with this directory on their PYTHONPATH. Prints the PYTHONPATH to use:
#   PYTHONPATH=$(bash scripts/reference-py.sh) .venv/bin/python tools/make_vision_fixtures.py
# `--datasets` adds, in front, what LeRobot needs to write a dataset
# (tools/make_video_fixtures.py), at LeRobot's own pins (datasets < 5, av < 16,
# huggingface_hub < 0.36: datasets 5 fails to fingerprint a table there):
#   PYTHONPATH=$(bash scripts/reference-py.sh --datasets) .venv/bin/python tools/make_video_fixtures.py
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
source scripts/env.sh >/dev/null
dir="${VADF_REFERENCE_PY:-$HOME/.cache/vadf-rs/reference-py}"
stamp="$dir/.installed-2"
# lerobot imports huggingface_hub: the venv's, at transformers' pins (the qwen fixtures')
bash scripts/pip-requirements.sh scripts/requirements-qwen.txt
if [ ! -e "$stamp" ]; then
  # lerobot and the modules its diffusion policy imports, each without dependencies
  "$VIRTUAL_ENV/bin/pip" install --quiet --upgrade --no-deps --target "$dir" \
    torchvision==0.28.0 pillow==13.0.0 lerobot==0.4.4 \
    accelerate==1.16.0 av==18.1.1 datasets==5.2.0 deepdiff==9.3.0 diffusers==0.43.0 \
    dill==0.4.1 draccus==0.11.6 einops==0.8.2 future==1.0.0 imageio==2.38.2 \
    iso8601==2.1.0 mergedeep==1.3.4 multiprocess==0.70.19 mypy_extensions==1.2.0 \
    orderly_set==5.5.0 pandas==3.1.2 pyarrow==26.0.1 python_dateutil==4.0.0 pytz==2026.6 \
    pyyaml_include==2.2 pyserial==3.5 toml==0.10.2 typing_inspect==0.9.0 tzdata==2026.6 \
    xxhash==4.1.0 requests==2.34.2 urllib3==2.8.1 idna==3.22 certifi==2026.10.19.post1 \
    charset_normalizer==3.5.3 regex==2026.12.10 importlib_metadata==10.2.0 zipp==4.1.2 \
    tqdm==4.70.2 >&2
  touch "$stamp"
fi
if [ "${1:-}" = "--datasets" ]; then
  extra="$dir-datasets"
  if [ ! -e "$extra/.installed-1" ]; then
    "$VIRTUAL_ENV/bin/pip" install --quiet --upgrade --no-deps --target "$extra" \
      datasets==4.8.5 av==15.1.0 huggingface_hub==0.35.3 fsspec==2026.2.0 filelock==4.7.0 \
      httpx==0.29.0 httpcore==1.0.9 anyio==4.16.0 sniffio==1.3.1 h11==0.16.0 packaging==26.4 \
      pyyaml==6.0.5 jsonlines==4.0.0 attrs==26.1.0 hf_xet==1.8.2 >&2
    touch "$extra/.installed-1"
  fi
  echo "$extra:$dir"
else
  echo "$dir"
fi
