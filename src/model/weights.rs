//! Model weights: safetensors files holding exactly SPEC section 6's tensors (f32, PyTorch's
//! names and shapes, so a module built with `nn.TransformerEncoderLayer(d, h, 4d, gelu,
//! batch_first, norm_first)` layers under those names loads them unchanged), with the model
//! config as JSON under `__metadata__["config"]`. Loading checks every name, shape and dtype.

use super::config::{Decoder, ModelConfig};
use crate::bridge::random::{key_of, normal, philox4x32_10, uniform01};
use crate::error::{Error, Result};
use crate::io::tokens::TOKEN;
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// One host tensor of the weights.
#[derive(Clone, Debug, PartialEq)]
pub struct Param {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

/// How PyTorch initialises a tensor by default (what `unshuffle init` reproduces).
#[derive(Clone, Copy, Debug)]
enum Init {
    /// U(-b, b): Linear weights and biases (b = 1/sqrt(fan_in)), MHA's in_proj (xavier).
    Uniform(f64),
    Constant(f32),
    /// N(0, 1): nn.Embedding.
    Normal,
}

/// Every tensor of a model, in file order, with its shape and default initialisation.
fn layout(c: &ModelConfig) -> Vec<(String, Vec<usize>, Init)> {
    let d = c.d;
    let lin = |fan_in: usize| Init::Uniform(1.0 / (fan_in as f64).sqrt());
    let mut v: Vec<(String, Vec<usize>, Init)> = Vec::new();
    let linear = |v: &mut Vec<_>, name: &str, out: usize, inp: usize| {
        v.push((format!("{name}.weight"), vec![out, inp], lin(inp)));
        v.push((format!("{name}.bias"), vec![out], lin(inp)));
    };
    let norm = |v: &mut Vec<(String, Vec<usize>, Init)>, name: &str| {
        v.push((format!("{name}.weight"), vec![d], Init::Constant(1.0)));
        v.push((format!("{name}.bias"), vec![d], Init::Constant(0.0)));
    };
    linear(&mut v, "encoder.0", d, TOKEN);
    linear(&mut v, "encoder.2", d, d);
    v.push(("type_embedding.weight".into(), vec![2, d], Init::Normal));
    for i in 0..c.layers {
        let p = format!("layers.{i}");
        // MultiheadAttention._reset_parameters: xavier_uniform_ in_proj, zero biases; the
        // out_proj weight keeps Linear's default.
        let xavier = (6.0 / (d + 3 * d) as f64).sqrt();
        v.push((
            format!("{p}.self_attn.in_proj_weight"),
            vec![3 * d, d],
            Init::Uniform(xavier),
        ));
        v.push((
            format!("{p}.self_attn.in_proj_bias"),
            vec![3 * d],
            Init::Constant(0.0),
        ));
        v.push((format!("{p}.self_attn.out_proj.weight"), vec![d, d], lin(d)));
        v.push((
            format!("{p}.self_attn.out_proj.bias"),
            vec![d],
            Init::Constant(0.0),
        ));
        linear(&mut v, &format!("{p}.linear1"), 4 * d, d);
        linear(&mut v, &format!("{p}.linear2"), d, 4 * d);
        norm(&mut v, &format!("{p}.norm1"));
        norm(&mut v, &format!("{p}.norm2"));
    }
    norm(&mut v, "final_norm");
    linear(&mut v, "decoder.0", d, d);
    linear(&mut v, "decoder.2", 10, d);
    if c.decoder == Decoder::Pointer {
        linear(&mut v, "pointer.query", d, d);
        linear(&mut v, "pointer.key", d, d);
        linear(&mut v, "pointer.stay", 1, d);
    }
    v
}

/// A model's configuration and tensors, on the host.
#[derive(Clone, Debug, PartialEq)]
pub struct Weights {
    pub config: ModelConfig,
    pub params: BTreeMap<String, Param>,
}

fn format(path: &Path, msg: impl Into<String>) -> Error {
    Error::Format {
        path: path.to_path_buf(),
        msg: msg.into(),
    }
}

impl Weights {
    /// PyTorch's default initialisation, drawn from Philox under `seed` (tensor j, element i
    /// uses counter (i, j, 0, 0)): deterministic, not bit-equal to torch's own generator.
    pub fn init(config: ModelConfig, seed: u64) -> Result<Self> {
        config.validate()?;
        let key = key_of(seed);
        let params = layout(&config)
            .into_iter()
            .enumerate()
            .map(|(j, (name, shape, init))| {
                let n: usize = shape.iter().product();
                let data = (0..n as u32)
                    .map(|i| {
                        let counter = [i, j as u32, 0, 0];
                        match init {
                            Init::Uniform(b) => {
                                let u = uniform01(philox4x32_10(counter, key)[0]) as f64;
                                ((2.0 * u - 1.0) * b) as f32
                            }
                            Init::Constant(c) => c,
                            Init::Normal => normal(counter, key),
                        }
                    })
                    .collect();
                (name, Param { shape, data })
            })
            .collect();
        Ok(Self { config, params })
    }

    pub fn get(&self, name: &str) -> &Param {
        self.params
            .get(name)
            .unwrap_or_else(|| panic!("weights were validated but miss {name}"))
    }

    /// Loads and checks a weights file: its config, then every expected tensor's presence,
    /// dtype, shape and finiteness, and no tensor beyond them.
    pub fn load(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|source| Error::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let st = safetensors::SafeTensors::deserialize(&bytes)
            .map_err(|e| format(path, format!("not a valid safetensors file: {e}")))?;
        let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes)
            .map_err(|e| format(path, format!("unreadable header: {e}")))?;
        let config_json = meta
            .metadata()
            .as_ref()
            .and_then(|m| m.get("config"))
            .ok_or_else(|| format(path, "no model config in __metadata__[\"config\"]"))?;
        let config: ModelConfig = serde_json::from_str(config_json)
            .map_err(|e| format(path, format!("model config: {e}")))?;
        config
            .validate()
            .map_err(|e| format(path, format!("model config: {e}")))?;
        let expected = layout(&config);
        let mut params = BTreeMap::new();
        for (name, shape, _) in &expected {
            let view = st
                .tensor(name)
                .map_err(|_| format(path, format!("missing tensor `{name}` (shape {shape:?})")))?;
            if view.dtype() != safetensors::Dtype::F32 {
                return Err(format(
                    path,
                    format!("`{name}` is {:?}, expected F32", view.dtype()),
                ));
            }
            if view.shape() != shape.as_slice() {
                return Err(format(
                    path,
                    format!("`{name}` has shape {:?}, expected {shape:?}", view.shape()),
                ));
            }
            let data: Vec<f32> = view
                .data()
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect();
            if let Some(i) = data.iter().position(|v| !v.is_finite()) {
                return Err(format(path, format!("`{name}` element {i} is {}", data[i])));
            }
            params.insert(
                name.clone(),
                Param {
                    shape: shape.clone(),
                    data,
                },
            );
        }
        let unexpected: Vec<&str> = st
            .names()
            .into_iter()
            .filter(|n| !params.contains_key(*n))
            .collect();
        if !unexpected.is_empty() {
            return Err(format(
                path,
                format!("unexpected tensors {unexpected:?} for this config"),
            ));
        }
        Ok(Self { config, params })
    }

    /// Writes the weights atomically (temporary file, then rename).
    pub fn save(&self, path: &Path) -> Result<()> {
        let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = self
            .params
            .iter()
            .map(|(name, p)| {
                let view = safetensors::tensor::TensorView::new(
                    safetensors::Dtype::F32,
                    p.shape.clone(),
                    bytemuck::cast_slice(&p.data),
                )
                .expect("shape matches data");
                (name.clone(), view)
            })
            .collect();
        let meta = HashMap::from([(
            "config".to_string(),
            serde_json::to_string(&self.config).expect("config serialises"),
        )]);
        let bytes = safetensors::serialize(views, Some(meta))
            .map_err(|e| format(path, format!("cannot encode: {e}")))?;
        crate::io::write_atomic(path, &bytes)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_round_trip_and_every_defect_is_named() {
        let dir = std::env::temp_dir().join(format!("unshuffle-weights-{}", std::process::id()));
        let path = dir.join("w.safetensors");
        let mut config = ModelConfig::small();
        config.d = 16;
        config.heads = 2;
        config.layers = 2;
        let w = Weights::init(config.clone(), 3).unwrap();
        w.save(&path).unwrap();
        assert_eq!(Weights::load(&path).unwrap(), w);
        // Default init: LayerNorm weight 1, in_proj bias 0, Linear weights inside 1/sqrt(fan_in).
        assert!(w
            .get("layers.1.norm2.weight")
            .data
            .iter()
            .all(|&v| v == 1.0));
        assert!(w
            .get("layers.0.self_attn.in_proj_bias")
            .data
            .iter()
            .all(|&v| v == 0.0));
        assert!(w
            .get("encoder.0.weight")
            .data
            .iter()
            .all(|v| v.abs() <= 1.0 / 24f32.sqrt()));

        let mut bad = w.clone();
        bad.params.get_mut("decoder.2.weight").unwrap().shape = vec![10, 8];
        bad.params
            .get_mut("decoder.2.weight")
            .unwrap()
            .data
            .truncate(80);
        bad.save(&path).unwrap();
        let err = Weights::load(&path).unwrap_err().to_string();
        assert!(
            err.contains("`decoder.2.weight` has shape [10, 8], expected [10, 16]"),
            "{err}"
        );

        let mut bad = w.clone();
        bad.params.remove("final_norm.bias");
        bad.save(&path).unwrap();
        let err = Weights::load(&path).unwrap_err().to_string();
        assert!(err.contains("missing tensor `final_norm.bias`"), "{err}");

        let mut bad = w.clone();
        bad.params.insert(
            "extra".into(),
            Param {
                shape: vec![1],
                data: vec![0.0],
            },
        );
        bad.save(&path).unwrap();
        assert!(Weights::load(&path)
            .unwrap_err()
            .to_string()
            .contains("unexpected tensors [\"extra\"]"));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
