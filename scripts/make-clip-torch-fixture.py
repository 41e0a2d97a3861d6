#!/usr/bin/env python3
"""Writes tests/fixtures/clip-tiny/pytorch_model.bin: the tiny CLIP fixture's
model.safetensors as a PyTorch zip checkpoint, the layout of a Hugging Face repository that
has no model.safetensors (run once by a developer; the output is committed).

`gaze clip fetch` falls back to a repository's pytorch_model.bin and converts it to
safetensors with its own reader (src/vlm/clip/torch_zip.rs); tests/model/clip_fetch.rs serves
this file from a local copy of the hub's protocol and checks that the conversion gives back
model.safetensors byte for byte.

The checkpoint is saved the way `transformers`' save_pretrained(safe_serialization=False)
and older versions saved theirs: torch.save of the state dict, an OrderedDict that carries
a `_metadata` attribute (pickled as BUILD state). Values are unchanged, but three storage
layouts that real checkpoints have are exercised:
  - tensors that share one storage at different offsets (one layer's q/k/v projections
    as views of a single [3d, d] tensor, as a fused projection leaves them);
  - a non-contiguous tensor (a transposed view);
  - float16 and bfloat16 storages besides float32.

Needs a throw-away venv (not part of the repo):
    python3 -m venv /tmp/ptvenv
    /tmp/ptvenv/bin/pip install torch==2.13.0 safetensors
    /tmp/ptvenv/bin/python scripts/make-clip-torch-fixture.py
"""
import collections
import os
import zipfile
from pathlib import Path

import torch
from safetensors.torch import load_file

ROOT = Path(__file__).resolve().parent.parent
FIXTURE = ROOT / "tests" / "fixtures" / "clip-tiny"


def main():
    tensors = load_file(str(FIXTURE / "model.safetensors"))
    state = collections.OrderedDict((k, tensors[k]) for k in sorted(tensors))

    # One storage for three tensors, at offsets 0, d*d and 2*d*d.
    prefix = "vision_model.encoder.layers.0.self_attn."
    names = [prefix + p + "_proj.weight" for p in ("q", "k", "v")]
    fused = torch.cat([state[n] for n in names]).contiguous()
    d = state[names[0]].shape[0]
    for i, n in enumerate(names):
        state[n] = fused[i * d : (i + 1) * d]
        assert state[n].storage_offset() == i * d * d
    # A transposed view: the same values, strides (1, rows).
    name = "text_model.encoder.layers.1.mlp.fc1.weight"
    state[name] = state[name].t().contiguous().t()
    assert not state[name].is_contiguous()
    for k in state:
        assert torch.equal(state[k], tensors[k]), k

    # What nn.Module.state_dict() attaches (version numbers per module).
    state._metadata = collections.OrderedDict([("", {"version": 1})])
    out = FIXTURE / "pytorch_model.bin"
    torch.save(state, str(out))
    os.chmod(out, 0o644)

    back = torch.load(str(out), weights_only=True)
    assert list(back) == list(state)
    for k in state:
        assert torch.equal(back[k], tensors[k]) and back[k].dtype == tensors[k].dtype, k
    with zipfile.ZipFile(out) as z:
        entries = z.namelist()
    print(f"{out}: {out.stat().st_size / 1e6:.2f} MB, {len(state)} tensors, {len(entries)} zip entries "
          f"(torch {torch.__version__}); first entries: {entries[:3]}")


if __name__ == "__main__":
    main()
