//! The shapes of a CLIP model, read from a Hugging Face `config.json`.
//!
//! Keys a `config.json` leaves out take the defaults of `transformers`' `CLIPTextConfig` and
//! `CLIPVisionConfig`, which are also the shapes of `openai/clip-vit-base-patch32`.

use std::path::Path;

use serde::Deserialize;

use super::ClipError;

/// The nonlinearity of the transformer blocks' MLPs (`hidden_act`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
pub enum Activation {
    /// `x * sigmoid(1.702 x)`, OpenAI's CLIP.
    #[serde(rename = "quick_gelu")]
    QuickGelu,
    /// Exact (erf) GELU.
    #[serde(rename = "gelu")]
    Gelu,
    /// Tanh approximation of GELU.
    #[serde(rename = "gelu_new", alias = "gelu_pytorch_tanh", alias = "gelu_fast")]
    GeluTanh,
    #[serde(rename = "relu")]
    Relu,
    /// `x * sigmoid(x)`.
    #[serde(rename = "silu", alias = "swish")]
    Silu,
}

/// The text transformer's shapes (`text_config`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default)]
pub struct TextConfig {
    pub vocab_size: i64,
    pub hidden_size: i64,
    pub intermediate_size: i64,
    pub num_hidden_layers: i64,
    pub num_attention_heads: i64,
    /// The context length (77 for CLIP).
    pub max_position_embeddings: i64,
    pub hidden_act: Activation,
    pub layer_norm_eps: f64,
    pub bos_token_id: i64,
    /// Pooling takes the hidden state at the first `eos_token_id`; configs written before
    /// transformers' PR #24773 say 2 here, which means "at the largest token id", as
    /// `transformers` does for them.
    pub eos_token_id: i64,
}

impl Default for TextConfig {
    fn default() -> Self {
        TextConfig {
            vocab_size: 49408,
            hidden_size: 512,
            intermediate_size: 2048,
            num_hidden_layers: 12,
            num_attention_heads: 8,
            max_position_embeddings: 77,
            hidden_act: Activation::QuickGelu,
            layer_norm_eps: 1e-5,
            bos_token_id: 49406,
            eos_token_id: 49407,
        }
    }
}

/// The vision transformer's shapes (`vision_config`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default)]
pub struct VisionConfig {
    pub hidden_size: i64,
    pub intermediate_size: i64,
    pub num_hidden_layers: i64,
    pub num_attention_heads: i64,
    pub num_channels: i64,
    pub image_size: i64,
    pub patch_size: i64,
    pub hidden_act: Activation,
    pub layer_norm_eps: f64,
}

impl Default for VisionConfig {
    fn default() -> Self {
        VisionConfig {
            hidden_size: 768,
            intermediate_size: 3072,
            num_hidden_layers: 12,
            num_attention_heads: 12,
            num_channels: 3,
            image_size: 224,
            patch_size: 32,
            hidden_act: Activation::QuickGelu,
            layer_norm_eps: 1e-5,
        }
    }
}

/// A whole CLIP model's shapes: the top level of `config.json`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default)]
pub struct ClipConfig {
    pub text_config: TextConfig,
    pub vision_config: VisionConfig,
    /// Dimension of the shared embedding space (512 for ViT-B/32).
    pub projection_dim: i64,
}

impl Default for ClipConfig {
    fn default() -> Self {
        ClipConfig { text_config: TextConfig::default(), vision_config: VisionConfig::default(), projection_dim: 512 }
    }
}

impl ClipConfig {
    /// `openai/clip-vit-base-patch32`'s shapes.
    pub fn vit_b32() -> Self {
        ClipConfig::default()
    }

    /// Parses the text of a `config.json`.
    pub fn from_json(text: &str) -> Result<Self, ClipError> {
        let config: ClipConfig =
            serde_json::from_str(text).map_err(|e| ClipError::Config(format!("not a CLIP config.json: {e}")))?;
        config.validate()?;
        Ok(config)
    }

    /// Reads and parses a `config.json`.
    pub fn from_file(path: &Path) -> Result<Self, ClipError> {
        let text = std::fs::read_to_string(path).map_err(|e| ClipError::Io { path: path.to_path_buf(), source: e })?;
        Self::from_json(&text).map_err(|e| match e {
            ClipError::Config(m) => ClipError::Config(format!("{}: {m}", path.display())),
            other => other,
        })
    }

    /// Every tensor of the Hugging Face checkpoint layout this config describes, by name, with
    /// its shape: what the model is built from (the loader's check, made without building
    /// it), so that a download can be checked before it is installed. Tensors a checkpoint
    /// may carry that inference does not use (`logit_scale`, `*.position_ids`) are not
    /// listed; see [`ClipConfig::is_unused_tensor`].
    pub fn tensor_shapes(&self) -> std::collections::BTreeMap<String, Vec<i64>> {
        let mut out = std::collections::BTreeMap::new();
        let mut put = |name: String, shape: &[i64]| {
            out.insert(name, shape.to_vec());
        };
        let mut encoder = |tower: &str, d: i64, mlp: i64, layers: i64| {
            for i in 0..layers {
                let l = format!("{tower}.encoder.layers.{i}");
                for p in ["q_proj", "k_proj", "v_proj", "out_proj"] {
                    put(format!("{l}.self_attn.{p}.weight"), &[d, d]);
                    put(format!("{l}.self_attn.{p}.bias"), &[d]);
                }
                for n in ["layer_norm1", "layer_norm2"] {
                    put(format!("{l}.{n}.weight"), &[d]);
                    put(format!("{l}.{n}.bias"), &[d]);
                }
                put(format!("{l}.mlp.fc1.weight"), &[mlp, d]);
                put(format!("{l}.mlp.fc1.bias"), &[mlp]);
                put(format!("{l}.mlp.fc2.weight"), &[d, mlp]);
                put(format!("{l}.mlp.fc2.bias"), &[d]);
            }
        };
        let (t, v) = (&self.text_config, &self.vision_config);
        encoder("text_model", t.hidden_size, t.intermediate_size, t.num_hidden_layers);
        encoder("vision_model", v.hidden_size, v.intermediate_size, v.num_hidden_layers);
        let (dt, dv) = (t.hidden_size, v.hidden_size);
        let patches = self.grid() * self.grid();
        for (name, shape) in [
            ("text_model.embeddings.token_embedding.weight", vec![t.vocab_size, dt]),
            ("text_model.embeddings.position_embedding.weight", vec![t.max_position_embeddings, dt]),
            ("text_model.final_layer_norm.weight", vec![dt]),
            ("text_model.final_layer_norm.bias", vec![dt]),
            ("vision_model.embeddings.class_embedding", vec![dv]),
            ("vision_model.embeddings.patch_embedding.weight", vec![dv, v.num_channels, v.patch_size, v.patch_size]),
            ("vision_model.embeddings.position_embedding.weight", vec![patches + 1, dv]),
            ("vision_model.pre_layrnorm.weight", vec![dv]),
            ("vision_model.pre_layrnorm.bias", vec![dv]),
            ("vision_model.post_layernorm.weight", vec![dv]),
            ("vision_model.post_layernorm.bias", vec![dv]),
            ("visual_projection.weight", vec![self.projection_dim, dv]),
            ("text_projection.weight", vec![self.projection_dim, dt]),
        ] {
            out.insert(name.to_string(), shape);
        }
        out
    }

    /// Tensors a Hugging Face CLIP checkpoint may carry that inference does not use.
    pub fn is_unused_tensor(name: &str) -> bool {
        name == "logit_scale" || name.ends_with("position_ids")
    }

    /// Where this config's shapes differ from `other`'s (`text_config.hidden_size 16, not
    /// 512`), in a fixed order; empty when the models have the same tensors. Token ids,
    /// activations and epsilons are not shapes and are not compared.
    pub fn shape_differences(&self, other: &ClipConfig) -> Vec<String> {
        let (a, b) = (self, other);
        let fields = [
            ("text_config.vocab_size", a.text_config.vocab_size, b.text_config.vocab_size),
            ("text_config.hidden_size", a.text_config.hidden_size, b.text_config.hidden_size),
            ("text_config.intermediate_size", a.text_config.intermediate_size, b.text_config.intermediate_size),
            ("text_config.num_hidden_layers", a.text_config.num_hidden_layers, b.text_config.num_hidden_layers),
            ("text_config.num_attention_heads", a.text_config.num_attention_heads, b.text_config.num_attention_heads),
            (
                "text_config.max_position_embeddings",
                a.text_config.max_position_embeddings,
                b.text_config.max_position_embeddings,
            ),
            ("vision_config.hidden_size", a.vision_config.hidden_size, b.vision_config.hidden_size),
            ("vision_config.intermediate_size", a.vision_config.intermediate_size, b.vision_config.intermediate_size),
            ("vision_config.num_hidden_layers", a.vision_config.num_hidden_layers, b.vision_config.num_hidden_layers),
            (
                "vision_config.num_attention_heads",
                a.vision_config.num_attention_heads,
                b.vision_config.num_attention_heads,
            ),
            ("vision_config.num_channels", a.vision_config.num_channels, b.vision_config.num_channels),
            ("vision_config.image_size", a.vision_config.image_size, b.vision_config.image_size),
            ("vision_config.patch_size", a.vision_config.patch_size, b.vision_config.patch_size),
            ("projection_dim", a.projection_dim, b.projection_dim),
        ];
        fields.into_iter().filter(|(_, x, y)| x != y).map(|(name, x, y)| format!("{name} {x}, not {y}")).collect()
    }

    /// Number of patches along each side of the image.
    pub fn grid(&self) -> i64 {
        self.vision_config.image_size / self.vision_config.patch_size
    }

    fn validate(&self) -> Result<(), ClipError> {
        let t = &self.text_config;
        let v = &self.vision_config;
        let positive = [
            ("text_config.vocab_size", t.vocab_size),
            ("text_config.hidden_size", t.hidden_size),
            ("text_config.intermediate_size", t.intermediate_size),
            ("text_config.num_hidden_layers", t.num_hidden_layers),
            ("text_config.num_attention_heads", t.num_attention_heads),
            ("text_config.max_position_embeddings", t.max_position_embeddings),
            ("vision_config.hidden_size", v.hidden_size),
            ("vision_config.intermediate_size", v.intermediate_size),
            ("vision_config.num_hidden_layers", v.num_hidden_layers),
            ("vision_config.num_attention_heads", v.num_attention_heads),
            ("vision_config.num_channels", v.num_channels),
            ("vision_config.image_size", v.image_size),
            ("vision_config.patch_size", v.patch_size),
            ("projection_dim", self.projection_dim),
        ];
        for (name, value) in positive {
            if value <= 0 {
                return Err(ClipError::Config(format!("{name} must be positive, got {value}")));
            }
        }
        if t.hidden_size % t.num_attention_heads != 0 {
            return Err(ClipError::Config(format!(
                "text_config.hidden_size ({}) is not divisible by num_attention_heads ({})",
                t.hidden_size, t.num_attention_heads
            )));
        }
        if v.hidden_size % v.num_attention_heads != 0 {
            return Err(ClipError::Config(format!(
                "vision_config.hidden_size ({}) is not divisible by num_attention_heads ({})",
                v.hidden_size, v.num_attention_heads
            )));
        }
        if v.image_size % v.patch_size != 0 {
            return Err(ClipError::Config(format!(
                "vision_config.image_size ({}) is not a multiple of patch_size ({})",
                v.image_size, v.patch_size
            )));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn missing_keys_take_the_vit_b32_defaults() {
        let c = ClipConfig::from_json(r#"{"text_config": {"hidden_size": 64, "num_attention_heads": 4}}"#).unwrap();
        assert_eq!(c.text_config.hidden_size, 64);
        assert_eq!(c.text_config.vocab_size, 49408);
        assert_eq!(c.vision_config, VisionConfig::default());
        assert_eq!(c.projection_dim, 512);
        assert_eq!(c.grid(), 7);
    }

    #[test]
    fn openai_vit_b32_config_json_parses_to_its_shapes() {
        // config.json of openai/clip-vit-base-patch32 as written before transformers' PR
        // #24773 (bos 0, eos 2), trimmed of its generation keys; reproduced from memory,
        // as the hub cannot be reached here.
        let c = ClipConfig::from_json(include_str!("../../../tests/fixtures/clip-tiny/vit-b32-config.json")).unwrap();
        let want = ClipConfig {
            text_config: TextConfig { bos_token_id: 0, eos_token_id: 2, ..TextConfig::default() },
            ..ClipConfig::vit_b32()
        };
        assert_eq!(c, want);
    }

    #[test]
    fn activations_parse_by_their_hf_names() {
        for (name, act) in [
            ("quick_gelu", Activation::QuickGelu),
            ("gelu", Activation::Gelu),
            ("gelu_new", Activation::GeluTanh),
            ("gelu_pytorch_tanh", Activation::GeluTanh),
            ("relu", Activation::Relu),
            ("silu", Activation::Silu),
        ] {
            let c = ClipConfig::from_json(&format!(r#"{{"vision_config": {{"hidden_act": "{name}"}}}}"#)).unwrap();
            assert_eq!(c.vision_config.hidden_act, act);
        }
        let e = ClipConfig::from_json(r#"{"vision_config": {"hidden_act": "mish"}}"#).unwrap_err();
        assert!(e.to_string().contains("mish"), "{e}");
    }

    #[test]
    fn inconsistent_shapes_are_refused() {
        let e = ClipConfig::from_json(r#"{"vision_config": {"image_size": 200}}"#).unwrap_err();
        assert!(e.to_string().contains("patch_size"), "{e}");
        let e = ClipConfig::from_json(r#"{"text_config": {"hidden_size": 100}}"#).unwrap_err();
        assert!(e.to_string().contains("num_attention_heads"), "{e}");
    }
}
