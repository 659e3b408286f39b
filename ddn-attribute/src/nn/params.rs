//! The parameter store: named trainable variables on one device, created through scopes.

use std::collections::{BTreeMap, BTreeSet};

use candle_core::{Device, Tensor, Var};
use rand::{Rng, RngExt};

use crate::error::{AttributeError, Result};

/// Named tensors as shapes and flat f32 values (what checkpoints hold).
pub type FlatTensors = BTreeMap<String, (Vec<usize>, Vec<f32>)>;

/// `t` as (shape, flat values), one entry of [`FlatTensors`].
pub fn flatten(t: &Tensor) -> Result<(Vec<usize>, Vec<f32>)> {
    Ok((t.dims().to_vec(), t.flatten_all()?.to_vec1::<f32>()?))
}

/// The tensor `key` of `values` on `device`, which must have shape `dims`; `what` names the
/// kind of tensor in the errors ("model", "optimiser").
pub fn restore(
    values: &FlatTensors,
    key: &str,
    dims: &[usize],
    what: &str,
    device: &Device,
) -> Result<Tensor> {
    let (shape, flat) = values.get(key).ok_or_else(|| {
        AttributeError::Mismatch(format!("checkpoint has no {what} tensor {key:?}"))
    })?;
    if shape.as_slice() != dims {
        return Err(AttributeError::Mismatch(format!(
            "{what} tensor {key:?} has shape {shape:?} in the checkpoint, want {dims:?}"
        )));
    }
    Ok(Tensor::from_vec(flat.clone(), shape.as_slice(), device)?)
}

/// How a new variable's values are drawn.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Init {
    /// Every value the same (1 for norm gains, 0 for biases).
    Const(f32),
    /// Uniform in (−bound, bound), drawn from the caller's RNG one value at a time in
    /// row-major order (`rng.random_range(-bound..bound)`).
    Uniform(f32),
}

impl Init {
    /// Uniform in ±1/√fan_in: PyTorch's default for `nn.Linear` weights and biases and for
    /// every `nn.LSTM` tensor (with fan_in = hidden size).
    pub fn fan_in(fan_in: usize) -> Init {
        Init::Uniform(1.0 / (fan_in as f32).sqrt())
    }

    fn values(self, n: usize, rng: &mut (impl Rng + ?Sized)) -> Vec<f32> {
        match self {
            Init::Const(c) => vec![c; n],
            Init::Uniform(bound) => (0..n).map(|_| rng.random_range(-bound..bound)).collect(),
        }
    }
}

/// The trainable variables of a model, by name (sorted, so saving and iterating are
/// deterministic), all on one device. Variables are created through a [`Scope`]
/// ([`root`](Self::root) or [`pp`](Self::pp)), which prefixes their names the way candle's
/// `VarBuilder::pp` does: `params.pp("encoder").pp("0").pp("qkv")` names `encoder.0.qkv.*`.
///
/// Each variable also records whether [`AdamW`](super::AdamW) applies weight decay to it
/// (matrices yes; biases, norms and embeddings no).
#[derive(Debug)]
pub struct Params {
    vars: BTreeMap<String, Var>,
    decayed: BTreeSet<String>,
    device: Device,
}

impl Params {
    /// An empty store whose variables will live on `device`.
    pub fn new(device: &Device) -> Params {
        Params {
            vars: BTreeMap::new(),
            decayed: BTreeSet::new(),
            device: device.clone(),
        }
    }

    /// The device of every variable.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// A scope with no prefix.
    pub fn root(&mut self) -> Scope<'_> {
        Scope {
            params: self,
            prefix: String::new(),
        }
    }

    /// A scope that prefixes names with `name.`.
    pub fn pp(&mut self, name: &str) -> Scope<'_> {
        Scope {
            params: self,
            prefix: format!("{name}."),
        }
    }

    /// The variables, by name.
    pub fn vars(&self) -> &BTreeMap<String, Var> {
        &self.vars
    }

    /// The variable `name`, if there is one.
    pub fn get(&self, name: &str) -> Option<&Var> {
        self.vars.get(name)
    }

    /// Whether [`AdamW`](super::AdamW) decays the variable `name`.
    pub fn decays(&self, name: &str) -> bool {
        self.decayed.contains(name)
    }

    /// Scalar parameters in all.
    pub fn num_params(&self) -> usize {
        self.vars.values().map(|v| v.elem_count()).sum()
    }

    /// Every variable as flat f32 values with its shape.
    pub fn export(&self) -> Result<FlatTensors> {
        self.vars
            .iter()
            .map(|(k, v)| Ok((k.clone(), flatten(v.as_tensor())?)))
            .collect()
    }

    /// Overwrites every variable from `values` (names prefixed by `prefix`); a missing name
    /// or another shape is an error naming it. Extra entries in `values` are ignored (a
    /// checkpoint also holds optimiser moments).
    pub fn import(&self, prefix: &str, values: &FlatTensors) -> Result<()> {
        for (name, var) in &self.vars {
            var.set(&restore(
                values,
                &format!("{prefix}{name}"),
                var.dims(),
                "model",
                &self.device,
            )?)?;
        }
        Ok(())
    }

    fn add(
        &mut self,
        name: String,
        shape: &[usize],
        values: Vec<f32>,
        decay: bool,
    ) -> Result<Tensor> {
        if self.vars.contains_key(&name) {
            return Err(AttributeError::Mismatch(format!(
                "parameter {name:?} is defined twice"
            )));
        }
        let t = Tensor::from_vec(values, shape, &self.device)?;
        let var = Var::from_tensor(&t)?;
        let out = var.as_tensor().clone();
        if decay {
            self.decayed.insert(name.clone());
        }
        self.vars.insert(name, var);
        Ok(out)
    }
}

/// A name prefix inside a [`Params`] store, through which layers create their variables
/// (candle's `VarBuilder`, without its hidden initialiser: values come from [`Init`] and the
/// caller's seeded RNG, because candle's CPU RNG cannot be seeded).
#[derive(Debug)]
pub struct Scope<'a> {
    params: &'a mut Params,
    prefix: String,
}

impl Scope<'_> {
    /// A sub-scope: names get `name.` appended to this scope's prefix.
    pub fn pp(&mut self, name: &str) -> Scope<'_> {
        Scope {
            prefix: format!("{}{name}.", self.prefix),
            params: self.params,
        }
    }

    /// This scope again, for a sub-layer that names its variables at the same level.
    pub fn reborrow(&mut self) -> Scope<'_> {
        Scope {
            prefix: self.prefix.clone(),
            params: self.params,
        }
    }

    /// The device of the store.
    pub fn device(&self) -> &Device {
        &self.params.device
    }

    /// The full name `name` gets in this scope.
    pub fn full_name(&self, name: &str) -> String {
        format!("{}{name}", self.prefix)
    }

    /// A new variable `name` of `shape`, drawn by `init`, that AdamW does not decay (biases,
    /// norm gains, embeddings). A name already in the store is an error.
    pub fn var(
        &mut self,
        name: &str,
        shape: &[usize],
        init: Init,
        rng: &mut (impl Rng + ?Sized),
    ) -> Result<Tensor> {
        let values = init.values(shape.iter().product(), rng);
        self.params.add(self.full_name(name), shape, values, false)
    }

    /// [`var`](Self::var) for a weight matrix, which AdamW decays.
    pub fn decayed_var(
        &mut self,
        name: &str,
        shape: &[usize],
        init: Init,
        rng: &mut (impl Rng + ?Sized),
    ) -> Result<Tensor> {
        let values = init.values(shape.iter().product(), rng);
        self.params.add(self.full_name(name), shape, values, true)
    }

    /// A constant-initialised variable that AdamW does not decay (needs no RNG).
    pub fn const_var(&mut self, name: &str, shape: &[usize], value: f32) -> Result<Tensor> {
        let n = shape.iter().product();
        self.params
            .add(self.full_name(name), shape, vec![value; n], false)
    }
}

/// The variables of `params` that `grads` gives no gradient, or an all-zero one, by name.
/// CANDLE-NOTES trap 1: candle's fused layer norm and softmax pass no gradient and nothing
/// errors; every trainable model's tests check that this is empty after one backward pass.
pub fn missing_gradients(
    params: &Params,
    grads: &candle_core::backprop::GradStore,
) -> Result<Vec<String>> {
    let mut out = Vec::new();
    for (name, var) in params.vars() {
        let norm = match grads.get(var.as_tensor()) {
            Some(g) => g.sqr()?.sum_all()?.to_scalar::<f32>()?,
            None => 0.0,
        };
        if norm <= 0.0 {
            out.push(name.clone());
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn scopes_name_like_candle_and_refuse_twins() {
        let mut p = Params::new(&Device::Cpu);
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        {
            let mut enc = p.pp("encoder");
            let mut l0 = enc.pp("0");
            l0.pp("qkv")
                .decayed_var("weight", &[6, 2], Init::fan_in(2), &mut rng)
                .unwrap();
            l0.const_var("gain", &[2], 1.0).unwrap();
            assert_eq!(l0.full_name("x"), "encoder.0.x");
        }
        p.root()
            .var("type_embedding", &[2, 2], Init::Uniform(0.1), &mut rng)
            .unwrap();
        let names: Vec<&str> = p.vars().keys().map(String::as_str).collect();
        assert_eq!(
            names,
            ["encoder.0.gain", "encoder.0.qkv.weight", "type_embedding"]
        );
        assert!(p.decays("encoder.0.qkv.weight"));
        assert!(!p.decays("encoder.0.gain") && !p.decays("type_embedding"));
        assert_eq!(p.num_params(), 12 + 2 + 4);
        let e = p
            .pp("encoder")
            .pp("0")
            .const_var("gain", &[2], 0.0)
            .unwrap_err()
            .to_string();
        assert!(e.contains("encoder.0.gain") && e.contains("twice"), "{e}");
    }

    #[test]
    fn init_is_seeded_and_bounded() {
        let draw = |seed| {
            let mut p = Params::new(&Device::Cpu);
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            p.root()
                .var("w", &[50, 4], Init::fan_in(4), &mut rng)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        };
        let a = draw(3);
        assert_eq!(a, draw(3));
        assert_ne!(a, draw(4));
        assert!(a.iter().all(|x| x.abs() < 0.5));
        assert!(a.iter().any(|x| x.abs() > 0.4), "spread over the range");
    }

    #[test]
    fn export_import_round_trip_and_errors() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut a = Params::new(&Device::Cpu);
        a.pp("l")
            .decayed_var("weight", &[3, 2], Init::fan_in(2), &mut rng)
            .unwrap();
        a.pp("l")
            .var("bias", &[3], Init::fan_in(2), &mut rng)
            .unwrap();
        let mut b = Params::new(&Device::Cpu);
        b.pp("l").const_var("weight", &[3, 2], 0.0).unwrap();
        b.pp("l").const_var("bias", &[3], 0.0).unwrap();
        let saved: FlatTensors = a
            .export()
            .unwrap()
            .into_iter()
            .map(|(k, v)| (format!("model.{k}"), v))
            .collect();
        b.import("model.", &saved).unwrap();
        assert_eq!(a.export().unwrap(), b.export().unwrap());
        let mut short = saved.clone();
        short.remove("model.l.bias");
        let e = b.import("model.", &short).unwrap_err().to_string();
        assert!(e.contains("model.l.bias"), "{e}");
        let mut other = saved;
        other.insert("model.l.bias".into(), (vec![4], vec![0.0; 4]));
        let e = b.import("model.", &other).unwrap_err().to_string();
        assert!(e.contains("[4]") && e.contains("[3]"), "{e}");
    }
}
