//! Model weights: safetensors files holding exactly SPEC section 6's tensors (f32, PyTorch's
//! names and shapes, so a module built with `nn.TransformerEncoderLayer(d, h, 4d, gelu,
//! batch_first, norm_first)` layers under those names loads them unchanged), with the model
//! config as JSON under `__metadata__["config"]`. Loading checks every name, shape and dtype.

use super::config::ModelConfig;
use super::net::{Init, Net, Spec};
use crate::error::{Error, Result};
use crate::rng::{key_of, normal, philox4x32_10, uniform01};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// One host tensor of the weights.
#[derive(Clone, Debug, PartialEq)]
pub struct Param {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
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
        let params = Net::layout(&config)
            .params()
            .into_iter()
            .enumerate()
            .map(|(j, spec)| {
                let Spec { name, shape, init } = spec.clone();
                let data = (0..spec.numel() as u32)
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

    /// The parameters as the model's typed tree (every name was checked at load or init).
    pub fn net(&self) -> Net<&Param> {
        Net::layout(&self.config).map(&mut |s| self.get(&s.name))
    }

    pub fn get(&self, name: &str) -> &Param {
        self.params
            .get(name)
            .unwrap_or_else(|| panic!("weights were validated but miss {name}"))
    }

    /// Loads and checks a weights file: its config, then every expected tensor's presence,
    /// dtype, shape and finiteness, and no tensor beyond them.
    pub fn load(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(Error::io(path))?;
        Self::from_safetensors(path, &bytes, "")
    }

    /// The weights held in a safetensors file's bytes under `prefix` (`""` for a weights file;
    /// a training checkpoint keeps them under `w.` beside the optimiser's state), with every
    /// check of [`Weights::load`]; `path` names the file in errors.
    pub fn from_safetensors(path: &Path, bytes: &[u8], prefix: &str) -> Result<Self> {
        let st = safetensors::SafeTensors::deserialize(bytes)
            .map_err(|e| format(path, format!("not a valid safetensors file: {e}")))?;
        let (_, meta) = safetensors::SafeTensors::read_metadata(bytes)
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
        let layout = Net::layout(&config);
        let mut params = BTreeMap::new();
        for Spec { name, shape, .. } in layout.params() {
            let view = st.tensor(&format!("{prefix}{name}")).map_err(|_| {
                format(
                    path,
                    format!("missing tensor `{prefix}{name}` (shape {shape:?})"),
                )
            })?;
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
            .filter_map(|n| n.strip_prefix(prefix))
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
        crate::io::write_atomic(path, &self.encode(path)?)
    }

    /// The safetensors file's bytes (`path` names it in an error).
    pub fn encode(&self, path: &Path) -> Result<Vec<u8>> {
        let meta = HashMap::from([("config".to_string(), self.config_json())]);
        safetensors::serialize(self.views(""), Some(meta))
            .map_err(|e| format(path, format!("cannot encode: {e}")))
    }

    /// The config as `__metadata__["config"]` holds it.
    pub fn config_json(&self) -> String {
        serde_json::to_string(&self.config).expect("config serialises")
    }

    /// Every tensor as a safetensors view named `{prefix}{name}`.
    pub fn views(&self, prefix: &str) -> Vec<(String, safetensors::tensor::TensorView<'_>)> {
        self.params
            .iter()
            .map(|(name, p)| {
                let view = safetensors::tensor::TensorView::new(
                    safetensors::Dtype::F32,
                    p.shape.clone(),
                    bytemuck::cast_slice(&p.data),
                )
                .expect("shape matches data");
                (format!("{prefix}{name}"), view)
            })
            .collect()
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
        let net = w.net();
        assert!(net.layers[1].norm2.weight.data.iter().all(|&v| v == 1.0));
        assert!(net.layers[0].in_proj.bias.data.iter().all(|&v| v == 0.0));
        let bound = 1.0 / 24f32.sqrt();
        assert!(net
            .encoder
            .hidden
            .weight
            .data
            .iter()
            .all(|v| v.abs() <= bound));

        let layout = Net::layout(&config);
        let name = |spec: &Spec| spec.name.clone();
        let (decoder_weight, final_bias) = (
            name(&layout.decoder.out.weight),
            name(&layout.final_norm.bias),
        );
        let mut bad = w.clone();
        let p = bad.params.get_mut(&decoder_weight).unwrap();
        p.shape = vec![10, 8];
        p.data.truncate(80);
        bad.save(&path).unwrap();
        let err = Weights::load(&path).unwrap_err().to_string();
        let want = format!("`{decoder_weight}` has shape [10, 8], expected [10, 16]");
        assert!(err.contains(&want), "{err}");

        let mut bad = w.clone();
        bad.params.remove(&final_bias);
        bad.save(&path).unwrap();
        let err = Weights::load(&path).unwrap_err().to_string();
        assert!(
            err.contains(&format!("missing tensor `{final_bias}`")),
            "{err}"
        );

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
