//! The denoiser's parameters as one typed tree (SPEC section 6), generic over what a parameter
//! is: its layout ([`Spec`]: PyTorch's name, shape and default initialisation), host tensors
//! (`&Param`), device tensors ([`Tensor`]) or gradients (`Vec<f32>`). This file is the only one
//! that spells PyTorch's parameter names; inference, training and the f64 reference of the
//! tests all walk the same structs, and the forward passes of its layers live here.

use super::config::{Decoder, ModelConfig, PAIR_FEATURES, PAIR_HIDDEN};
use crate::backend::tensor::Tensor;
use crate::backend::Device;
use crate::error::Result;
use crate::ops::linear::Fused;
use crate::ops::Activation;
use crate::tokens::TOKEN;

/// LayerNorm epsilon (PyTorch's default).
pub const LN_EPS: f32 = 1e-5;

/// The pointer decoder's residual scale: x0_hat = sum_j p_j a_j + p_stay a_i +
/// `POINTER_RESIDUAL` dec_i (SPEC section 6).
pub const POINTER_RESIDUAL: f32 = 0.1;

/// How PyTorch initialises a tensor by default (what `unshuffle init` reproduces).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Init {
    /// U(-b, b): Linear weights and biases (b = 1/sqrt(fan_in)), MHA's in_proj (xavier).
    Uniform(f64),
    Constant(f32),
    /// N(0, 1): nn.Embedding.
    Normal,
}

/// A parameter's place in the weights file.
#[derive(Clone, Debug, PartialEq)]
pub struct Spec {
    /// PyTorch's name (`layers.0.self_attn.in_proj_weight`).
    pub name: String,
    pub shape: Vec<usize>,
    pub init: Init,
}

impl Spec {
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }
}

/// `nn.Linear(inp, out)`: weight `[out, inp]`, bias `[out]`.
#[derive(Clone, Debug)]
pub struct Linear<P> {
    pub weight: P,
    pub bias: P,
}

/// `nn.LayerNorm(d)`: weight and bias `[d]`.
#[derive(Clone, Debug)]
pub struct Norm<P> {
    pub weight: P,
    pub bias: P,
}

/// Linear -> GELU -> Linear (`nn.Sequential` indices 0 and 2): the token encoder and the
/// decoder.
#[derive(Clone, Debug)]
pub struct Mlp<P> {
    pub hidden: Linear<P>,
    pub out: Linear<P>,
}

/// PyTorch's `TransformerEncoderLayer(d, h, 4d, gelu, batch_first, norm_first)`.
#[derive(Clone, Debug)]
pub struct EncoderLayer<P> {
    pub norm1: Norm<P>,
    /// `self_attn.in_proj_{weight,bias}`: q | k | v, `[3d, d]`.
    pub in_proj: Linear<P>,
    pub out_proj: Linear<P>,
    pub norm2: Norm<P>,
    pub linear1: Linear<P>,
    pub linear2: Linear<P>,
}

/// The pointer decoder's projections: query and key `[d, d]`, stay `[1, d]`.
#[derive(Clone, Debug)]
pub struct PointerHead<P> {
    pub query: Linear<P>,
    pub key: Linear<P>,
    pub stay: Linear<P>,
}

/// The whole model.
#[derive(Clone, Debug)]
pub struct Net<P> {
    pub encoder: Mlp<P>,
    /// `type_embedding.weight` `[2, d]`: row 0 query tokens, row 1 context tokens.
    pub types: P,
    pub layers: Vec<EncoderLayer<P>>,
    pub final_norm: Norm<P>,
    pub decoder: Mlp<P>,
    pub pointer: Option<PointerHead<P>>,
    /// Beyond SPEC (`model::pairs`): Linear(13, 32) -> GELU -> Linear(32, L h + 1) on the
    /// standardised comparison vectors, `pair.0.*` and `pair.2.*`.
    pub pair: Option<Mlp<P>>,
}

impl<P> Linear<P> {
    pub fn map<'a, Q>(&'a self, f: &mut impl FnMut(&'a P) -> Q) -> Linear<Q> {
        Linear {
            weight: f(&self.weight),
            bias: f(&self.bias),
        }
    }

    fn each_mut(&mut self, f: &mut impl FnMut(&mut P)) {
        f(&mut self.weight);
        f(&mut self.bias);
    }
}

impl<P> Norm<P> {
    pub fn map<'a, Q>(&'a self, f: &mut impl FnMut(&'a P) -> Q) -> Norm<Q> {
        Norm {
            weight: f(&self.weight),
            bias: f(&self.bias),
        }
    }

    fn each_mut(&mut self, f: &mut impl FnMut(&mut P)) {
        f(&mut self.weight);
        f(&mut self.bias);
    }
}

impl<P> Mlp<P> {
    pub fn map<'a, Q>(&'a self, f: &mut impl FnMut(&'a P) -> Q) -> Mlp<Q> {
        Mlp {
            hidden: self.hidden.map(f),
            out: self.out.map(f),
        }
    }

    fn each_mut(&mut self, f: &mut impl FnMut(&mut P)) {
        self.hidden.each_mut(f);
        self.out.each_mut(f);
    }
}

impl<P> EncoderLayer<P> {
    /// Fields in file order (struct literals evaluate in the order written).
    pub fn map<'a, Q>(&'a self, f: &mut impl FnMut(&'a P) -> Q) -> EncoderLayer<Q> {
        EncoderLayer {
            in_proj: self.in_proj.map(f),
            out_proj: self.out_proj.map(f),
            linear1: self.linear1.map(f),
            linear2: self.linear2.map(f),
            norm1: self.norm1.map(f),
            norm2: self.norm2.map(f),
        }
    }

    fn each_mut(&mut self, f: &mut impl FnMut(&mut P)) {
        self.in_proj.each_mut(f);
        self.out_proj.each_mut(f);
        self.linear1.each_mut(f);
        self.linear2.each_mut(f);
        self.norm1.each_mut(f);
        self.norm2.each_mut(f);
    }
}

impl<P> PointerHead<P> {
    pub fn map<'a, Q>(&'a self, f: &mut impl FnMut(&'a P) -> Q) -> PointerHead<Q> {
        PointerHead {
            query: self.query.map(f),
            key: self.key.map(f),
            stay: self.stay.map(f),
        }
    }

    fn each_mut(&mut self, f: &mut impl FnMut(&mut P)) {
        self.query.each_mut(f);
        self.key.each_mut(f);
        self.stay.each_mut(f);
    }
}

impl<P> Net<P> {
    /// The same tree with `f` applied to every parameter, in file order.
    pub fn map<'a, Q>(&'a self, f: &mut impl FnMut(&'a P) -> Q) -> Net<Q> {
        Net {
            encoder: self.encoder.map(f),
            types: f(&self.types),
            layers: self.layers.iter().map(|l| l.map(f)).collect(),
            final_norm: self.final_norm.map(f),
            decoder: self.decoder.map(f),
            pointer: self.pointer.as_ref().map(|p| p.map(f)),
            pair: self.pair.as_ref().map(|p| p.map(f)),
        }
    }

    /// Visits every parameter mutably, in file order.
    pub fn each_mut(&mut self, f: &mut impl FnMut(&mut P)) {
        self.encoder.each_mut(f);
        f(&mut self.types);
        self.layers.iter_mut().for_each(|l| l.each_mut(f));
        self.final_norm.each_mut(f);
        self.decoder.each_mut(f);
        if let Some(p) = self.pointer.as_mut() {
            p.each_mut(f);
        }
        if let Some(p) = self.pair.as_mut() {
            p.each_mut(f);
        }
    }

    /// Every parameter in file order.
    pub fn params(&self) -> Vec<&P> {
        let mut all = Vec::new();
        self.map(&mut |p| all.push(p));
        all
    }
}

impl Net<Spec> {
    /// Every tensor of a model with PyTorch's names, shapes and default initialisations.
    pub fn layout(c: &ModelConfig) -> Self {
        let d = c.d;
        let uniform = |fan_in: usize| Init::Uniform(1.0 / (fan_in as f64).sqrt());
        let spec = |name: String, shape: Vec<usize>, init| Spec { name, shape, init };
        let linear = |name: &str, out: usize, inp: usize| Linear {
            weight: spec(format!("{name}.weight"), vec![out, inp], uniform(inp)),
            bias: spec(format!("{name}.bias"), vec![out], uniform(inp)),
        };
        let norm = |name: &str| Norm {
            weight: spec(format!("{name}.weight"), vec![d], Init::Constant(1.0)),
            bias: spec(format!("{name}.bias"), vec![d], Init::Constant(0.0)),
        };
        let mlp = |name: &str, out: usize, inp: usize| Mlp {
            hidden: linear(&format!("{name}.0"), d, inp),
            out: linear(&format!("{name}.2"), out, d),
        };
        let layer = |i: usize| {
            let p = format!("layers.{i}");
            // MultiheadAttention._reset_parameters: xavier_uniform_ in_proj, zero biases; the
            // out_proj weight keeps Linear's default.
            let xavier = (6.0 / (d + 3 * d) as f64).sqrt();
            let mut out_proj = linear(&format!("{p}.self_attn.out_proj"), d, d);
            out_proj.bias.init = Init::Constant(0.0);
            EncoderLayer {
                norm1: norm(&format!("{p}.norm1")),
                in_proj: Linear {
                    weight: spec(
                        format!("{p}.self_attn.in_proj_weight"),
                        vec![3 * d, d],
                        Init::Uniform(xavier),
                    ),
                    bias: spec(
                        format!("{p}.self_attn.in_proj_bias"),
                        vec![3 * d],
                        Init::Constant(0.0),
                    ),
                },
                out_proj,
                norm2: norm(&format!("{p}.norm2")),
                linear1: linear(&format!("{p}.linear1"), 4 * d, d),
                linear2: linear(&format!("{p}.linear2"), d, 4 * d),
            }
        };
        Net {
            encoder: mlp("encoder", d, TOKEN),
            types: spec("type_embedding.weight".into(), vec![2, d], Init::Normal),
            layers: (0..c.layers).map(layer).collect(),
            final_norm: norm("final_norm"),
            decoder: mlp("decoder", crate::bridge::STATE, d),
            pointer: (c.decoder == Decoder::Pointer).then(|| PointerHead {
                query: linear("pointer.query", d, d),
                key: linear("pointer.key", d, d),
                stay: linear("pointer.stay", 1, d),
            }),
            // The output layer starts at zero: a fresh model's biases are 0, as without them.
            pair: c.pair_bias.as_ref().map(|_| {
                let mut out = linear("pair.2", c.layers * c.heads + 1, PAIR_HIDDEN);
                out.weight.init = Init::Constant(0.0);
                out.bias.init = Init::Constant(0.0);
                Mlp {
                    hidden: linear("pair.0", PAIR_HIDDEN, PAIR_FEATURES),
                    out,
                }
            }),
        }
    }
}

impl Linear<Tensor> {
    pub fn forward(&self, dev: &Device, x: &Tensor, act: Activation) -> Result<Tensor> {
        dev.linear(x, &self.weight, Some(&self.bias), act)
    }
}

impl Norm<Tensor> {
    pub fn forward(&self, dev: &Device, x: &Tensor) -> Result<Tensor> {
        dev.layer_norm(x, &self.weight, &self.bias, LN_EPS)
    }
}

impl Mlp<Tensor> {
    pub fn forward(&self, dev: &Device, x: &Tensor) -> Result<Tensor> {
        let h = self.hidden.forward(dev, x, Activation::Gelu)?;
        self.out.forward(dev, &h, Activation::None)
    }
}

impl EncoderLayer<Tensor> {
    /// x + attention(norm1(x)), then + feed-forward(norm2(.)): x `[B, N, d]`, mask `[B, N]`
    /// -> `[B, N, d]`. Each LayerNorm is fused into the linear layer that reads it and each
    /// residual add into the one that produces it.
    ///
    /// With `keep`, indices into the `B*N` token rows, only those rows go on past attention
    /// (every token still serves as a key and value): `[keep.len(), d]`, each row the same as
    /// the whole layer's. The last layer needs nothing more when only some tokens are read.
    /// `bias`: the attention logits' additive bias (`Device::attention`).
    pub fn forward(
        &self,
        dev: &Device,
        x: &Tensor,
        mask: &Tensor<u32>,
        heads: usize,
        keep: Option<&Tensor<u32>>,
        bias: Option<&Tensor>,
    ) -> Result<Tensor> {
        fn normed(n: &Norm<Tensor>) -> Fused<'_> {
            Fused {
                norm: Some((&n.weight, &n.bias, LN_EPS)),
                residual: None,
            }
        }
        let plus = |r| Fused {
            norm: None,
            residual: Some(r),
        };
        let (attn_in, ffn_in) = (&self.in_proj, &self.linear1);
        let qkv = dev.linear_fused(
            x,
            &attn_in.weight,
            Some(&attn_in.bias),
            Activation::None,
            normed(&self.norm1),
        )?;
        let mut att = dev.attention(&qkv, mask, heads, bias)?;
        let mut x = x.clone();
        if let Some(rows) = keep {
            let flat = |t: &Tensor| t.reshape(&[t.rows(), t.last_dim()]).expect("len");
            att = dev.gather_rows(&flat(&att), rows)?;
            x = dev.gather_rows(&flat(&x), rows)?;
        }
        let o = &self.out_proj;
        let x = dev.linear_fused(&att, &o.weight, Some(&o.bias), Activation::None, plus(&x))?;
        let (n2, out) = (&self.norm2, &self.linear2);
        dev.feed_forward(
            &x,
            (&n2.weight, &n2.bias, LN_EPS),
            (&ffn_in.weight, &ffn_in.bias),
            (&out.weight, &out.bias),
        )
    }
}
