//! `policy.safetensors`: the acting network in the safetensors format (Hugging Face's, readable
//! from Python, Rust and most ML tools), one f32 tensor per parameter named by its module path
//! (`self_q.fe.layers.0.weight`, …), with the run's resolved config (TOML, key `comix.config`)
//! and the network's sizes (`dims.*`) in the header's metadata — all a program needs to rebuild
//! the agents and act, without the trainer (`comix/examples/act.rs`).

use std::collections::HashMap;

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::{Tensor, TensorData};
use safetensors::tensor::TensorView;
use safetensors::{Dtype, SafeTensors};

use super::{CoMixNet, Policy};
use crate::Error;
use crate::config::Config;

/// Metadata key of the run's resolved config (TOML).
pub const CONFIG_KEY: &str = "comix.config";
/// Metadata key naming the format (`comix-policy`).
pub const FORMAT_KEY: &str = "format";
const FORMAT: &str = "comix-policy";

fn err(message: String) -> Error {
    Error::Weights { message }
}

/// Every float parameter of `net` as (dotted module path, shape, values), in traversal order.
pub fn named_parameters(net: &CoMixNet) -> Vec<(String, Vec<usize>, Vec<f32>)> {
    #[derive(Default)]
    struct Collect {
        path: Vec<String>,
        out: Vec<(String, Vec<usize>, Vec<f32>)>,
    }
    impl ModuleVisitor for Collect {
        fn enter_module(&mut self, name: &str, _container: &str) {
            self.path.push(name.to_string());
        }
        fn exit_module(&mut self, _name: &str, _container: &str) {
            self.path.pop();
        }
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let t = param.val();
            let shape = t.dims().to_vec();
            let values = t.into_data().try_into_vec::<f32>().unwrap_or_default();
            self.out.push((self.path.join("."), shape, values));
        }
    }
    let mut c = Collect::default();
    net.visit(&mut c);
    c.out
}

/// `net` as safetensors bytes with `metadata` (plus the format and the network's sizes).
pub fn to_safetensors(
    net: &CoMixNet,
    mut metadata: HashMap<String, String>,
) -> Result<Vec<u8>, Error> {
    let params = named_parameters(net);
    let bytes: Vec<Vec<u8>> = params
        .iter()
        .map(|(_, _, v)| v.iter().flat_map(|x| x.to_le_bytes()).collect())
        .collect();
    let mut views = Vec::with_capacity(params.len());
    for ((name, shape, _), b) in params.iter().zip(&bytes) {
        let view = TensorView::new(Dtype::F32, shape.clone(), b)
            .map_err(|e| err(format!("tensor {name}: {e}")))?;
        views.push((name.clone(), view));
    }
    metadata.insert(FORMAT_KEY.into(), FORMAT.into());
    let d = net.dims();
    for (k, v) in [
        ("dims.n_agents", d.n_agents),
        ("dims.obs_dim", d.obs_dim),
        ("dims.n_actions", d.n_actions),
        ("dims.hidden", d.hidden),
        ("dims.coord_hidden", d.coord_hidden),
        ("dims.mixer_hidden", d.mixer_hidden),
        ("dims.fe_layers", d.fe_layers),
        ("dims.msg_dim", d.msg_dim()),
    ] {
        metadata.insert(k.into(), v.to_string());
    }
    let share = match d.share {
        crate::config::Share::None => "none",
        crate::config::Share::Coord => "coord",
        crate::config::Share::All => "all",
    };
    metadata.insert("dims.share".into(), share.into());
    metadata.insert("dims.own_heads".into(), d.own_heads.to_string());
    safetensors::serialize(views, Some(metadata)).map_err(|e| err(e.to_string()))
}

/// The header metadata of safetensors bytes (reads the header only).
pub fn read_metadata(bytes: &[u8]) -> Result<HashMap<String, String>, Error> {
    let (_, meta) = SafeTensors::read_metadata(bytes).map_err(|e| err(e.to_string()))?;
    Ok(meta.metadata().clone().unwrap_or_default())
}

/// `net` with every float parameter read from `bytes` by name (shapes must match).
pub fn load_safetensors(net: CoMixNet, bytes: &[u8]) -> Result<CoMixNet, Error> {
    let file = SafeTensors::deserialize(bytes).map_err(|e| err(e.to_string()))?;
    let mut values = Vec::new();
    for (name, shape, _) in named_parameters(&net) {
        let t = file
            .tensor(&name)
            .map_err(|e| err(format!("tensor {name}: {e}")))?;
        if t.dtype() != Dtype::F32 || t.shape() != shape.as_slice() {
            return Err(err(format!(
                "tensor {name}: {:?} {:?} in the file, this network wants F32 {shape:?}",
                t.dtype(),
                t.shape()
            )));
        }
        let v: Vec<f32> = t
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        values.push(v);
    }
    Ok(replace_values(net, values))
}

fn replace_values(net: CoMixNet, values: Vec<Vec<f32>>) -> CoMixNet {
    struct Replace(std::vec::IntoIter<Vec<f32>>);
    impl burn::module::ModuleMapper for Replace {
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            let Some(v) = self.0.next() else {
                return param;
            };
            param.map(|t| Tensor::<D>::from_data(TensorData::new(v, t.shape()), &t.device()))
        }
    }
    net.map(&mut Replace(values.into_iter()))
}

impl Policy {
    /// This policy as `policy.safetensors` bytes, with `config` (the run's, TOML) and `extra`
    /// (e.g. `env_steps`) in the metadata.
    pub fn to_safetensors(
        &self,
        config: &Config,
        extra: &[(&str, String)],
    ) -> Result<Vec<u8>, Error> {
        let mut meta: HashMap<String, String> = extra
            .iter()
            .map(|(k, v)| ((*k).to_string(), v.clone()))
            .collect();
        meta.insert(CONFIG_KEY.into(), config.to_toml());
        to_safetensors(self.net(), meta)
    }

    /// The config and the policy of `policy.safetensors` bytes (the config from the metadata
    /// builds the network, the tensors fill it).
    pub fn from_safetensors(bytes: &[u8]) -> Result<(Config, Policy), Error> {
        let meta = read_metadata(bytes)?;
        if meta.get(FORMAT_KEY).map(String::as_str) != Some(FORMAT) {
            return Err(err(format!(
                "not a {FORMAT} file (metadata {FORMAT_KEY:?})"
            )));
        }
        let toml = meta
            .get(CONFIG_KEY)
            .ok_or_else(|| err(format!("no {CONFIG_KEY:?} in the metadata")))?;
        let config = Config::from_toml_str(
            toml,
            std::path::Path::new("<policy.safetensors metadata>"),
            &[],
        )?;
        let mut policy = Policy::new(&config.agent, &config.env.info(), 0);
        let net = load_safetensors(policy.net().clone(), bytes)?;
        policy.set_net(net)?;
        Ok((config, policy))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;

    fn config() -> Config {
        let text = "name = \"st\"\nseed = 2\n[env]\nkind = \"switch\"\nn_agents = 3\nhorizon = 12\n\
                    [agent]\nhidden = 8\ncoord_hidden = 8\nmixer_hidden = 4\n";
        Config::from_toml_str(text, std::path::Path::new("st.toml"), &[]).unwrap()
    }

    #[test]
    fn every_parameter_has_its_own_name() {
        let cfg = config();
        let p = Policy::new(&cfg.agent, &cfg.env.info(), 5);
        let named = named_parameters(p.net());
        let mut names: Vec<&str> = named.iter().map(|(n, _, _)| n.as_str()).collect();
        assert!(named.len() > 5, "{names:?}");
        names.sort_unstable();
        names.dedup();
        assert_eq!(names.len(), named.len(), "unique names: {names:?}");
        assert!(
            named
                .iter()
                .all(|(_, s, v)| s.iter().product::<usize>() == v.len())
        );
    }

    #[test]
    fn a_policy_round_trips_with_its_config_and_acts_the_same() {
        let cfg = config();
        let p = Policy::new(&cfg.agent, &cfg.env.info(), 5);
        let bytes = p
            .to_safetensors(&cfg, &[("env_steps", "1234".into())])
            .unwrap();
        let meta = read_metadata(&bytes).unwrap();
        assert_eq!(meta["env_steps"], "1234");
        assert_eq!(meta["dims.n_agents"], "3");
        let (cfg2, q) = Policy::from_safetensors(&bytes).unwrap();
        assert_eq!(cfg2.agent, cfg.agent);
        // (The record bytes hold parameter ids, which differ; the values must not.)
        assert_eq!(
            named_parameters(q.net()),
            named_parameters(p.net()),
            "same weights"
        );
    }

    #[test]
    fn a_file_of_another_network_is_refused_by_name_and_shape() {
        let cfg = config();
        let p = Policy::new(&cfg.agent, &cfg.env.info(), 5);
        let bytes = p.to_safetensors(&cfg, &[]).unwrap();
        let mut bigger = cfg.clone();
        bigger.agent.hidden = 16;
        let other = Policy::new(&bigger.agent, &bigger.env.info(), 5);
        let e = load_safetensors(other.net().clone(), &bytes)
            .unwrap_err()
            .to_string();
        assert!(e.contains("wants F32"), "{e}");
        assert!(Policy::from_safetensors(b"not safetensors").is_err());
    }
}
