#!/usr/bin/env python3
"""Makes the CLIP reference fixture and the committed CLIP tokenizer (run once by a developer;
the outputs are committed).

Outputs:
  - models/clip-tokenizer/tokenizer.json.gz: OpenAI CLIP's byte-level BPE as a Hugging Face
    `tokenizer.json`, built by `CLIPTokenizerFast` from `bpe_simple_vocab_16e6.txt.gz`, the
    vocabulary that ships inside PyPI's `open-clip-torch` wheel.
  - tests/fixtures/clip-tiny/: a tiny random `transformers.CLIPModel` (fixed seed) in the
    Hugging Face checkpoint layout (model.safetensors + config.json), a variant config with
    other activations, input images, and reference.json with the reference token ids,
    pixel data and embeddings; then pytorch_model.bin, the same weights as a PyTorch zip
    checkpoint, by scripts/make-clip-torch-fixture.py.

Reference implementations: transformers' CLIPModel and CLIPImageProcessor (the slow, PIL
one), and open_clip's SimpleTokenizer, which is OpenAI's original CLIP tokenizer (ftfy +
html unescape + whitespace clean-up + lower-case + BPE).

Needs a throw-away venv (not part of the repo):
    python3 -m venv /tmp/clipvenv
    /tmp/clipvenv/bin/pip install torch==2.13.0 transformers==4.57.6 open-clip-torch==3.3.0 \
        safetensors pillow ftfy regex
    /tmp/clipvenv/bin/python scripts/make-clip-fixture.py
"""
import gzip
import json
import os
import runpy
import shutil
import tempfile
from pathlib import Path

import numpy as np
import open_clip
import torch
import transformers
from open_clip.tokenizer import SimpleTokenizer
from PIL import Image
from safetensors.torch import save_file
from transformers import CLIPConfig, CLIPImageProcessor, CLIPModel, CLIPTokenizerFast

ROOT = Path(__file__).resolve().parent.parent
FIXTURE = ROOT / "tests" / "fixtures" / "clip-tiny"
TOKENIZER_OUT = ROOT / "models" / "clip-tokenizer" / "tokenizer.json.gz"
TEXTURES = ROOT / "config" / "scenes" / "textures"
SEED = 20240605

# Texts for the token-id and text-embedding tests. Most are tricky on purpose.
TEXTS = [
    "find the mug",
    "Point the camera at my hands!",
    "a photo of a cat.",
    "  Whitespace\t\tand\nnewlines   everywhere  ",
    "Café crème brûlée, naïve façade — déjà vu?",
    "emoji: 🤖📷 ☕️ 👍🏽 🇯🇵",
    "It’s “quoted” with ‘curly’ quotes",
    "Tom &amp; Jerry &lt;3 &#39;hi&#39; &#x263A; &quot;ok&quot;",
    "don't won't I'm you're they've we'll he'd SHE'S",
    "UPPER lower MiXeD 12345 3.14 1,000,000",
    "日本語のテキスト and 中文 and 한국어",
    "ﬁnd the ｃｕｐ ＮＯＷ",
    "punctuation!!! ... ?!? (brackets) [square] {curly} <angle> @#$%^&*_+=~`|\\/",
    "the <|endoftext|> token inside text",
    "",
    "look at the keyboard and mouse on the left side of the desk, next to the monitor, "
    "then move slowly to the right until you see the window, the plant, the lamp, the "
    "books on the shelf, the clock on the wall, the chair, the headphones and finally "
    "the bottle of water that stands behind the laptop near the coffee mug",
    "word " * 90,
]

# Inputs for the image tests: (file name, how it is made).
SYNTHETIC = [("synthetic_224.png", (224, 224)), ("synthetic_320x240.png", (320, 240)),
             ("synthetic_173x229.png", (173, 229))]
PHOTOS = [("coffee_160x107.png", "coffee_photo.png"), ("astronaut_160.png", "astronaut_photo.png")]


def tiny_config(act="quick_gelu", eos=49407):
    return CLIPConfig(
        text_config=dict(
            vocab_size=49408, hidden_size=12, intermediate_size=29, num_hidden_layers=2,
            num_attention_heads=2, max_position_embeddings=77, hidden_act=act,
            layer_norm_eps=1e-5, bos_token_id=49406, eos_token_id=eos, pad_token_id=1,
        ),
        vision_config=dict(
            hidden_size=16, intermediate_size=37, num_hidden_layers=2, num_attention_heads=2,
            num_channels=3, image_size=224, patch_size=32, hidden_act=act, layer_norm_eps=1e-5,
        ),
        projection_dim=10,
    )


def build_tokenizer(tmp: Path):
    """vocab.json + merges.txt from OpenAI's BPE file, exactly as SimpleTokenizer builds them."""
    bpe = Path(open_clip.__file__).parent / "bpe_simple_vocab_16e6.txt.gz"
    merges = gzip.open(bpe).read().decode("utf-8").split("\n")
    merges = merges[1 : 49152 - 256 - 2 + 1]
    merges = [tuple(m.split()) for m in merges]
    from open_clip.tokenizer import bytes_to_unicode

    vocab = list(bytes_to_unicode().values())
    vocab = vocab + [v + "</w>" for v in vocab]
    vocab += ["".join(m) for m in merges]
    vocab += ["<|startoftext|>", "<|endoftext|>"]
    (tmp / "vocab.json").write_text(json.dumps({t: i for i, t in enumerate(vocab)}, ensure_ascii=False))
    (tmp / "merges.txt").write_text("#version: 0.2\n" + "\n".join(" ".join(m) for m in merges) + "\n")
    tok = CLIPTokenizerFast(
        vocab_file=str(tmp / "vocab.json"), merges_file=str(tmp / "merges.txt"),
        unk_token="<|endoftext|>", bos_token="<|startoftext|>", eos_token="<|endoftext|>",
        pad_token="<|endoftext|>", model_max_length=77,
    )
    tok.save_pretrained(str(tmp / "hf"))
    raw = (tmp / "hf" / "tokenizer.json").read_bytes()
    TOKENIZER_OUT.parent.mkdir(parents=True, exist_ok=True)
    with open(TOKENIZER_OUT, "wb") as f:
        # mtime=0 keeps the gzip byte-identical across runs.
        with gzip.GzipFile(fileobj=f, mode="wb", compresslevel=9, mtime=0) as gz:
            gz.write(raw)
    assert len(vocab) == 49408
    return tok


def synthetic_image(w, h, rng):
    """Smooth colour fields with a few discs and a little noise: compresses well, yet is
    not so smooth that resampling errors would hide."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    img = np.stack([
        128 + 100 * np.sin(x / w * 6.3 + rng.uniform(0, 6)),
        128 + 100 * np.cos(y / h * 4.1 + rng.uniform(0, 6)),
        128 + 90 * np.sin((x + y) / (w + h) * 9.0),
    ], axis=-1)
    for _ in range(4):
        cx, cy, r = rng.uniform(0, w), rng.uniform(0, h), rng.uniform(8, min(w, h) / 3)
        mask = (x - cx) ** 2 + (y - cy) ** 2 < r * r
        img[mask] = rng.uniform(0, 255, size=3)
    img += rng.normal(0, 2, size=img.shape)
    return Image.fromarray(np.clip(np.round(img), 0, 255).astype(np.uint8), "RGB")


class OpenAITokenizer(SimpleTokenizer):
    """OpenAI's original CLIP tokenizer (clip/simple_tokenizer.py). open_clip's
    SimpleTokenizer is the same code with the special tokens renamed to <start_of_text> and
    <end_of_text>; OpenAI's spell them <|startoftext|> and <|endoftext|>, and a literal one
    in the text becomes that special token (as in Hugging Face's tokenizers)."""

    def __init__(self):
        super().__init__()
        for old, new in (("<start_of_text>", "<|startoftext|>"), ("<end_of_text>", "<|endoftext|>")):
            i = self.encoder.pop(old)
            self.encoder[new] = i
            self.decoder[i] = new
            del self.cache[old]
            self.cache[new] = new
        import regex

        self.pat = regex.compile(
            r"""<\|startoftext\|>|<\|endoftext\|>|'s|'t|'re|'ve|'m|'ll|'d|[\p{L}]+|[\p{N}]|[^\s\p{L}\p{N}]+""",
            regex.IGNORECASE,
        )

    def tokenize(self, text, context_length=77):
        ids = [self.sot_token_id] + self.encode(text) + [self.eot_token_id]
        if len(ids) > context_length:
            ids = ids[:context_length]
            ids[-1] = self.eot_token_id
        return ids


def to_list(t):
    return [float(v) for v in t.reshape(-1).tolist()]


def main():
    torch.manual_seed(SEED)
    rng = np.random.default_rng(SEED)
    # vit-b32-config.json (openai/clip-vit-base-patch32's config, for the benchmark) is
    # written by hand, not by this script: keep it.
    FIXTURE.mkdir(parents=True, exist_ok=True)
    for p in FIXTURE.iterdir():
        if p.name != "vit-b32-config.json":
            p.unlink()
    tmp = Path(tempfile.mkdtemp())

    hf_tok = build_tokenizer(tmp)
    oa_tok = OpenAITokenizer()

    # The tiny model. Its token embedding (49408 x 12, most of the file) is stored as
    # float16 and its patch embedding as bfloat16 to keep the fixture small, which also
    # exercises the loader's dtype conversion; the reference runs on the very values stored.
    config = tiny_config()
    model = CLIPModel(config).eval()
    state = {k: v.detach().clone().contiguous() for k, v in model.state_dict().items()
             if not k.endswith("position_ids")}
    state["text_model.embeddings.token_embedding.weight"] = (
        state["text_model.embeddings.token_embedding.weight"].to(torch.float16))
    state["vision_model.embeddings.patch_embedding.weight"] = (
        state["vision_model.embeddings.patch_embedding.weight"].to(torch.bfloat16))
    save_file(state, str(FIXTURE / "model.safetensors"), metadata={"format": "pt"})
    os.chmod(FIXTURE / "model.safetensors", 0o644)
    config.to_json_file(str(FIXTURE / "config.json"))
    model = CLIPModel.from_pretrained(str(FIXTURE), torch_dtype=torch.float32).eval()

    # Images: inputs, and what the reference preprocessing makes of them (224x224 uint8
    # after PIL's bicubic resize and centre crop; the float pixel values are exactly
    # (u8 / 255 - mean) / std of these, which is checked below).
    images = []
    for name, (w, h) in SYNTHETIC:
        im = synthetic_image(w, h, rng)
        im.save(FIXTURE / name, optimize=True)
        images.append(name)
    for name, src in PHOTOS:
        Image.open(TEXTURES / src).convert("RGB").save(FIXTURE / name, optimize=True)
        images.append(name)

    proc = CLIPImageProcessor()  # the defaults are openai/clip-vit-base-patch32's preprocessor
    mean = np.array(proc.image_mean, dtype=np.float32).reshape(3, 1, 1)
    std = np.array(proc.image_std, dtype=np.float32).reshape(3, 1, 1)
    image_refs = []
    pixel_batch = []
    for name in images:
        im = Image.open(FIXTURE / name).convert("RGB")
        pv = proc(images=im, return_tensors="pt")["pixel_values"]
        u8 = np.round((pv[0].numpy() * std + mean) * 255.0)
        assert u8.min() >= 0 and u8.max() <= 255
        recon = (u8.astype(np.float32) / 255.0 - mean) / std
        err = float(np.abs(recon - pv[0].numpy()).max())
        assert err < 1e-5, (name, err)
        ref = Image.fromarray(u8.astype(np.uint8).transpose(1, 2, 0), "RGB")
        if np.array_equal(np.asarray(ref), np.asarray(im)):
            ref_name = name  # already 224x224: preprocessing leaves the pixels as they are
        else:
            ref_name = name.replace(".png", ".ref224.png")
            ref.save(FIXTURE / ref_name, optimize=True)
        pixel_batch.append(pv)
        image_refs.append({"file": name, "size": list(im.size), "preprocessed": ref_name,
                           "pixel_sum": float(pv.double().sum()), "pixel_reconstruction_error": err})
    pixel_values = torch.cat(pixel_batch)
    with torch.no_grad():
        img_emb = model.get_image_features(pixel_values=pixel_values)
        img_emb = img_emb / img_emb.norm(dim=-1, keepdim=True)
    for ref, e in zip(image_refs, img_emb):
        ref["embedding"] = to_list(e)

    # Texts: OpenAI's token ids are the reference; HF's fast tokenizer's are recorded too.
    text_refs = []
    oa_ids = torch.zeros(len(TEXTS), 77, dtype=torch.long)  # 0-padded, as OpenAI's tokenize()
    for i, text in enumerate(TEXTS):
        ids = oa_tok.tokenize(text)
        oa_ids[i, : len(ids)] = torch.tensor(ids)
        hf = hf_tok(text, truncation=True, max_length=77)["input_ids"]
        text_refs.append({"text": text, "ids": ids, "hf_fast_ids": hf, "hf_fast_agrees": hf == ids,
                          "openai_bpe_tokens": len(oa_tok.encode(text))})
    with torch.no_grad():
        txt_emb = model.get_text_features(input_ids=oa_ids)
        txt_emb = txt_emb / txt_emb.norm(dim=-1, keepdim=True)
    for ref, e in zip(text_refs, txt_emb):
        ref["embedding"] = to_list(e)

    # Variant: exact GELU in the vision tower, tanh GELU in the text tower, and the legacy
    # eos_token_id = 2 of older configs (pooling at the argmax of the token ids), on the
    # same weights. Only its config is stored.
    variant = tiny_config()
    variant.vision_config.hidden_act = "gelu"
    variant.text_config.hidden_act = "gelu_new"
    variant.text_config.eos_token_id = 2
    vmodel = CLIPModel(variant).eval()
    vmodel.load_state_dict(model.state_dict())
    variant.to_json_file(str(FIXTURE / "config-variant.json"))
    with torch.no_grad():
        v_img = vmodel.get_image_features(pixel_values=pixel_values[:2])
        v_txt = vmodel.get_text_features(input_ids=oa_ids[:4])
    v_img = v_img / v_img.norm(dim=-1, keepdim=True)
    v_txt = v_txt / v_txt.norm(dim=-1, keepdim=True)

    reference = {
        "generator": {"transformers": transformers.__version__, "torch": torch.__version__,
                      "open_clip": open_clip.__version__, "seed": SEED},
        "image_mean": proc.image_mean, "image_std": proc.image_std,
        "images": image_refs,
        "texts": text_refs,
        "variant": {"config": "config-variant.json", "images": images[:2],
                    "image_embeddings": [to_list(e) for e in v_img],
                    "texts": TEXTS[:4], "text_embeddings": [to_list(e) for e in v_txt]},
    }
    (FIXTURE / "reference.json").write_text(json.dumps(reference, ensure_ascii=False, indent=1))
    shutil.rmtree(tmp)
    total = sum(p.stat().st_size for p in FIXTURE.iterdir())
    print(f"fixture: {total / 1e6:.2f} MB in {FIXTURE}; tokenizer: {TOKENIZER_OUT.stat().st_size / 1e6:.2f} MB")
    for r in text_refs:
        if not r["hf_fast_agrees"]:
            print("HF fast tokenizer differs from OpenAI's on:", repr(r["text"]))
    runpy.run_path(str(ROOT / "scripts" / "make-clip-torch-fixture.py"), run_name="__main__")


if __name__ == "__main__":
    os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
    main()
