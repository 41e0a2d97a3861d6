//! CLIP's two transformers, in the layout (and under the tensor names) of Hugging Face's
//! `CLIPModel`, so that a `model.safetensors` from the hub loads by name.
//!
//! After loading, [`ClipModel::prepare`] fuses each attention's q/k/v projections into one
//! matrix product and, if asked, turns the matrix weights into bfloat16; layer norms, the
//! residual stream, pooling and projections stay in f32.

use tch::nn;
use tch::{Kind, Tensor};

use super::config::{Activation, ClipConfig, TextConfig, VisionConfig};

/// Numeric precision of the transformers' matrix products.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Precision {
    /// `Bf16` on CPUs with native bfloat16 arithmetic (AVX512-BF16, which AMX CPUs have),
    /// `F32` elsewhere, where bfloat16 would be emulated and slow.
    #[default]
    Auto,
    /// f32 throughout: matches the reference to about 1e-6.
    F32,
    /// bfloat16 weights and activations inside the blocks (AMX / AVX-512-BF16 on CPUs that
    /// have them), f32 layer norms and residual stream. Faster; embeddings move by a small
    /// cosine distance (see the benchmark's report).
    Bf16,
}

impl Precision {
    /// What `Auto` means on this machine; the others stay as they are.
    pub fn resolve(self) -> Precision {
        match self {
            Precision::Auto if crate::cpu::native_bf16() => Precision::Bf16,
            Precision::Auto => Precision::F32,
            p => p,
        }
    }

    fn kind(self) -> Kind {
        match self.resolve() {
            Precision::Bf16 => Kind::BFloat16,
            _ => Kind::Float,
        }
    }
}

/// The initialisation `transformers` gives a fresh `CLIPModel` (`initializer_factor` 1), so
/// that a randomly initialised model has realistic activation scales (benchmarks).
fn randn(stdev: f64) -> nn::Init {
    nn::Init::Randn { mean: 0.0, stdev }
}

fn linear(p: nn::Path, i: i64, o: i64, stdev: f64, bias: bool) -> nn::Linear {
    let bs_init = bias.then_some(nn::Init::Const(0.0));
    nn::linear(p, i, o, nn::LinearConfig { ws_init: randn(stdev), bs_init, bias })
}

fn layer_norm(p: nn::Path, dim: i64, eps: f64) -> nn::LayerNorm {
    nn::layer_norm(p, vec![dim], nn::LayerNormConfig { eps, ..Default::default() })
}

const QUICK_GELU: f64 = 1.702;

fn activate(x: &Tensor, act: Activation) -> Tensor {
    match act {
        Activation::QuickGelu => x * (x * QUICK_GELU).sigmoid(),
        Activation::Silu => x.silu(),
        Activation::Gelu => x.gelu("none"),
        Activation::GeluTanh => x.gelu("tanh"),
        Activation::Relu => x.relu(),
    }
}

/// Multi-head self-attention (`self_attn`).
#[derive(Debug)]
struct Attention {
    /// `q_proj`, `k_proj`, `v_proj` as loaded; `prepare` fuses them into `qkv`.
    separate: Option<[nn::Linear; 3]>,
    /// q, k and v stacked into one `[3 D, D]` projection: one matrix product instead of three.
    qkv: Option<nn::Linear>,
    out_proj: nn::Linear,
    heads: i64,
}

impl Attention {
    fn new(p: nn::Path, dim: i64, heads: i64, layers: i64) -> Self {
        let in_std = (dim as f64).powf(-0.5) * ((2 * layers) as f64).powf(-0.5);
        let out_std = (dim as f64).powf(-0.5);
        let proj = |name: &str| linear(&p / name, dim, dim, in_std, true);
        Attention {
            separate: Some([proj("q_proj"), proj("k_proj"), proj("v_proj")]),
            qkv: None,
            out_proj: linear(&p / "out_proj", dim, dim, out_std, true),
            heads,
        }
    }

    fn prepare(&mut self, kind: Kind) {
        if let Some([q, k, v]) = self.separate.take() {
            let ws = Tensor::cat(&[&q.ws, &k.ws, &v.ws], 0).to_kind(kind);
            let bs = match (q.bs, k.bs, v.bs) {
                (Some(qb), Some(kb), Some(vb)) => Some(Tensor::cat(&[qb, kb, vb], 0).to_kind(kind)),
                _ => None,
            };
            self.qkv = Some(nn::Linear { ws, bs });
        }
        self.out_proj = cast_linear(&self.out_proj, kind);
    }

    /// `x`: `[B, N, D]` in the compute kind.
    fn forward(&self, x: &Tensor, causal: bool) -> Tensor {
        let (b, n, d) = x.size3().expect("attention input is [batch, tokens, dim]");
        let hd = d / self.heads;
        let qkv = match (&self.qkv, &self.separate) {
            (Some(qkv), _) => x.apply(qkv),
            (None, Some([q, k, v])) => Tensor::cat(&[x.apply(q), x.apply(k), x.apply(v)], -1),
            (None, None) => unreachable!("attention has either fused or separate projections"),
        };
        // [B, N, 3, H, hd] -> [3, B, H, N, hd]
        let qkv = qkv.view([b, n, 3, self.heads, hd]).permute([2, 0, 3, 1, 4]);
        let (q, k, v) = (qkv.get(0), qkv.get(1), qkv.get(2));
        // Default scale 1/sqrt(hd), as CLIP's `q * head_dim**-0.5`.
        let o = Tensor::scaled_dot_product_attention(&q, &k, &v, None::<Tensor>, 0.0, causal, None, false);
        o.transpose(1, 2).reshape([b, n, d]).apply(&self.out_proj)
    }
}

fn cast_linear(l: &nn::Linear, kind: Kind) -> nn::Linear {
    nn::Linear { ws: l.ws.to_kind(kind), bs: l.bs.as_ref().map(|b| b.to_kind(kind)) }
}

/// One pre-norm transformer block (`encoder.layers.N`).
#[derive(Debug)]
struct EncoderLayer {
    self_attn: Attention,
    layer_norm1: nn::LayerNorm,
    fc1: nn::Linear,
    fc2: nn::Linear,
    layer_norm2: nn::LayerNorm,
    act: Activation,
    kind: Kind,
}

impl EncoderLayer {
    fn new(p: nn::Path, dim: i64, mlp: i64, heads: i64, layers: i64, act: Activation, eps: f64) -> Self {
        let in_std = (dim as f64).powf(-0.5) * ((2 * layers) as f64).powf(-0.5);
        let fc_std = ((2 * dim) as f64).powf(-0.5);
        EncoderLayer {
            self_attn: Attention::new(&p / "self_attn", dim, heads, layers),
            layer_norm1: layer_norm(&p / "layer_norm1", dim, eps),
            fc1: linear(&p / "mlp" / "fc1", dim, mlp, fc_std, true),
            fc2: linear(&p / "mlp" / "fc2", mlp, dim, in_std, true),
            layer_norm2: layer_norm(&p / "layer_norm2", dim, eps),
            act,
            kind: Kind::Float,
        }
    }

    fn prepare(&mut self, kind: Kind) {
        self.self_attn.prepare(kind);
        if self.act == Activation::QuickGelu {
            // x sigmoid(1.702 x) = silu(1.702 x) / 1.702: with fc1 scaled by 1.702 and fc2's
            // weight by 1 / 1.702 the activation is one fused kernel instead of three.
            let scale = |l: &nn::Linear, f: f64, bias: bool| nn::Linear {
                ws: &l.ws * f,
                bs: l.bs.as_ref().map(|b| if bias { b * f } else { b.shallow_clone() }),
            };
            self.fc1 = scale(&self.fc1, QUICK_GELU, true);
            self.fc2 = scale(&self.fc2, 1.0 / QUICK_GELU, false);
            self.act = Activation::Silu;
        }
        self.fc1 = cast_linear(&self.fc1, kind);
        self.fc2 = cast_linear(&self.fc2, kind);
        self.kind = kind;
    }

    /// `x`: `[B, N, D]`, f32 residual stream.
    fn forward(&self, x: &Tensor, causal: bool) -> Tensor {
        let h = x.apply(&self.layer_norm1).to_kind(self.kind);
        let x = x + self.self_attn.forward(&h, causal).to_kind(Kind::Float);
        let h = x.apply(&self.layer_norm2).to_kind(self.kind).apply(&self.fc1);
        let h = activate(&h, self.act).apply(&self.fc2);
        x + h.to_kind(Kind::Float)
    }
}

#[derive(Debug)]
struct Encoder {
    layers: Vec<EncoderLayer>,
}

impl Encoder {
    fn new(p: nn::Path, dim: i64, mlp: i64, heads: i64, n: i64, act: Activation, eps: f64) -> Self {
        let p = &p / "layers";
        let layers = (0..n).map(|i| EncoderLayer::new(&p / i, dim, mlp, heads, n, act, eps)).collect();
        Encoder { layers }
    }

    fn forward(&self, x: Tensor, causal: bool) -> Tensor {
        self.layers.iter().fold(x, |x, l| l.forward(&x, causal))
    }
}

/// `vision_model`: patch embedding, class token, positions, pre-LN, blocks, post-LN of the
/// class token.
#[derive(Debug)]
struct VisionTransformer {
    class_embedding: Tensor,
    patch_embedding: nn::Conv2D,
    position_embedding: nn::Embedding,
    /// The patch convolution's weight as a `[D, C * P * P]` matrix in the compute kind,
    /// made by `prepare`: a stride-P convolution is one matrix product over the patches,
    /// and as such avoids oneDNN's per-call weight reordering.
    patch_matrix: Option<Tensor>,
    patch_size: i64,
    pre_layrnorm: nn::LayerNorm,
    encoder: Encoder,
    post_layernorm: nn::LayerNorm,
}

impl VisionTransformer {
    fn new(p: nn::Path, c: &VisionConfig) -> Self {
        let d = c.hidden_size;
        let e = &p / "embeddings";
        let positions = (c.image_size / c.patch_size).pow(2) + 1;
        let conv = nn::ConvConfig { stride: c.patch_size, bias: false, ws_init: randn(0.02), ..Default::default() };
        VisionTransformer {
            class_embedding: e.var("class_embedding", &[d], randn((d as f64).powf(-0.5))),
            patch_embedding: nn::conv2d(&e / "patch_embedding", c.num_channels, d, c.patch_size, conv),
            position_embedding: nn::embedding(
                &e / "position_embedding",
                positions,
                d,
                nn::EmbeddingConfig { ws_init: randn(0.02), ..Default::default() },
            ),
            patch_matrix: None,
            patch_size: c.patch_size,
            pre_layrnorm: layer_norm(&p / "pre_layrnorm", d, c.layer_norm_eps),
            encoder: Encoder::new(
                &p / "encoder",
                d,
                c.intermediate_size,
                c.num_attention_heads,
                c.num_hidden_layers,
                c.hidden_act,
                c.layer_norm_eps,
            ),
            post_layernorm: layer_norm(&p / "post_layernorm", d, c.layer_norm_eps),
        }
    }

    fn prepare(&mut self, kind: Kind) {
        let w = &self.patch_embedding.ws;
        self.patch_matrix = Some(w.reshape([w.size()[0], -1]).to_kind(kind));
        for l in &mut self.encoder.layers {
            l.prepare(kind);
        }
    }

    /// `[B, C, H, W]` -> `[B, patches, D]`, patches in row-major order as the conv's output.
    fn embed_patches(&self, pixels: &Tensor) -> Tensor {
        let Some(m) = &self.patch_matrix else {
            return pixels.apply(&self.patch_embedding).flatten(2, -1).transpose(1, 2);
        };
        let (b, c, h, w) = pixels.size4().expect("pixels are [batch, channels, height, width]");
        let p = self.patch_size;
        let (gh, gw) = (h / p, w / p);
        // [B, C, gh, P, gw, P] -> [B, gh, gw, C, P, P]: each patch flattened in the
        // weight's (channel, row, column) order.
        let patches = pixels
            .view([b, c, gh, p, gw, p])
            .permute([0, 2, 4, 1, 3, 5])
            .reshape([b, gh * gw, c * p * p])
            .to_kind(m.kind());
        patches.matmul(&m.tr()).to_kind(Kind::Float)
    }

    /// `pixels`: `[B, C, H, W]` f32 normalized -> pooled `[B, D]`.
    fn forward(&self, pixels: &Tensor) -> Tensor {
        let b = pixels.size()[0];
        let patches = self.embed_patches(pixels); // [B, P, D]
        let d = self.class_embedding.size()[0];
        let cls = self.class_embedding.view([1, 1, d]).expand([b, 1, d], false);
        let x = Tensor::cat(&[cls, patches], 1) + self.position_embedding.ws.unsqueeze(0);
        let x = self.encoder.forward(x.apply(&self.pre_layrnorm), false);
        x.select(1, 0).apply(&self.post_layernorm)
    }
}

/// `text_model`: token and position embeddings, causal blocks, final LN, end-of-text pooling.
#[derive(Debug)]
struct TextTransformer {
    token_embedding: nn::Embedding,
    position_embedding: nn::Embedding,
    encoder: Encoder,
    final_layer_norm: nn::LayerNorm,
}

impl TextTransformer {
    fn new(p: nn::Path, c: &TextConfig) -> Self {
        let d = c.hidden_size;
        let e = &p / "embeddings";
        let emb = nn::EmbeddingConfig { ws_init: randn(0.02), ..Default::default() };
        TextTransformer {
            token_embedding: nn::embedding(&e / "token_embedding", c.vocab_size, d, emb),
            position_embedding: nn::embedding(&e / "position_embedding", c.max_position_embeddings, d, emb),
            encoder: Encoder::new(
                &p / "encoder",
                d,
                c.intermediate_size,
                c.num_attention_heads,
                c.num_hidden_layers,
                c.hidden_act,
                c.layer_norm_eps,
            ),
            final_layer_norm: layer_norm(&p / "final_layer_norm", d, c.layer_norm_eps),
        }
    }

    /// `ids`: `[B, L]` int64, `pooled_at`: `[B]` int64 -> pooled `[B, D]`.
    fn forward(&self, ids: &Tensor, pooled_at: &Tensor) -> Tensor {
        let l = ids.size()[1];
        let x = ids.apply(&self.token_embedding) + self.position_embedding.ws.narrow(0, 0, l).unsqueeze(0);
        let x = self.encoder.forward(x, true).apply(&self.final_layer_norm);
        let b = ids.size()[0];
        let rows = Tensor::arange(b, (Kind::Int64, ids.device()));
        x.index(&[Some(rows), Some(pooled_at.shallow_clone())])
    }
}

/// A whole CLIP model: both towers and their projections into the shared space.
#[derive(Debug)]
pub(crate) struct ClipModel {
    text_model: TextTransformer,
    vision_model: VisionTransformer,
    visual_projection: nn::Linear,
    text_projection: nn::Linear,
}

impl ClipModel {
    /// Declares every tensor of the Hugging Face layout in `root` (randomly initialised).
    pub(crate) fn new(root: &nn::Path, c: &ClipConfig) -> Self {
        let t = c.text_config.hidden_size;
        let v = c.vision_config.hidden_size;
        ClipModel {
            text_model: TextTransformer::new(root / "text_model", &c.text_config),
            vision_model: VisionTransformer::new(root / "vision_model", &c.vision_config),
            visual_projection: linear(root / "visual_projection", v, c.projection_dim, (v as f64).powf(-0.5), false),
            text_projection: linear(root / "text_projection", t, c.projection_dim, (t as f64).powf(-0.5), false),
        }
    }

    /// Readies the loaded weights for inference (fused q/k/v, matrix weights in `precision`).
    pub(crate) fn prepare(&mut self, precision: Precision) {
        let kind = precision.kind();
        for l in &mut self.text_model.encoder.layers {
            l.prepare(kind);
        }
        self.vision_model.prepare(kind);
    }

    /// Image features, not normalized: `[B, C, H, W]` -> `[B, projection_dim]`.
    pub(crate) fn image_features(&self, pixels: &Tensor) -> Tensor {
        self.vision_model.forward(pixels).apply(&self.visual_projection)
    }

    /// Text features, not normalized: ids `[B, L]`, pooling positions `[B]`.
    pub(crate) fn text_features(&self, ids: &Tensor, pooled_at: &Tensor) -> Tensor {
        self.text_model.forward(ids, pooled_at).apply(&self.text_projection)
    }
}
