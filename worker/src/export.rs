//! A run's final networks as files that other tools open: one safetensors
//! file per net, its tensors named as PyTorch names the parameters of
//!
//! ```text
//! nn.Sequential(nn.Linear(in, h1), nn.ReLU(), nn.Linear(h1, h2), nn.ReLU(),
//!               nn.Linear(h2, 1))            # the actor adds nn.Tanh()
//! ```
//!
//! (`0.weight`, `0.bias`, `2.weight`, `2.bias`, `4.weight`, `4.bias`), each
//! weight in PyTorch's `[out, in]` layout, so that
//! `model.load_state_dict(safetensors.torch.load_file(path))` works. The
//! header's metadata says what the net is and how to feed it: the format,
//! the method's version, `w_j`, seed, training step, the layers, how
//! observations are normalised and how the actor's output maps to an
//! acceleration. The checkpoint's own layout ([`crate::checkpoint`]) stays
//! flat: it also carries the optimizers, and resumes bit-exactly.

use std::collections::BTreeMap;

use candle_core::Device;
use safetensors::tensor::TensorView;
use safetensors::Dtype;
use sim_core::STATE_DIM;

use crate::checkpoint::{CRITIC2, CRITIC2_TARGET};
use crate::config::{Algorithm, JobSpec};
use crate::mlp::{param_count, Dims, Mlp};

/// The `format` metadata value of these files.
pub const FORMAT: &str = "mergesweep.nets/1";

/// The nets exported, by the checkpoint's tensor name, which is also the
/// file's stem; `true` for the actor's nets, whose output goes through tanh.
pub const NETS: [(&str, bool); 4] =
    [("actor", true), ("critic", false), ("actor_target", true), ("critic_target", false)];

/// The nets TD3 adds to [`NETS`]: its second critic and that critic's target.
pub const TD3_NETS: [(&str, bool); 2] = [(CRITIC2, false), (CRITIC2_TARGET, false)];

/// The nets a run of `spec` has, as [`NETS`].
pub fn nets_of(spec: &JobSpec) -> Vec<(&'static str, bool)> {
    let twin: &[(&str, bool)] = if spec.ddpg.algorithm == Algorithm::Td3 { &TD3_NETS } else { &[] };
    NETS.iter().chain(twin).copied().collect()
}

/// Why a checkpoint's nets could not be exported.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    /// The nets file is no safetensors file of the expected tensors.
    #[error("the final networks are damaged: {0}")]
    Damaged(String),
}

/// The dims of each exported net under `spec`.
pub fn dims(spec: &JobSpec, actor: bool) -> Dims {
    let [h1, h2] = spec.ddpg.hidden;
    [if actor { STATE_DIM } else { STATE_DIM + 1 }, h1, h2, 1]
}

/// One net's parameters (the layout of [`Mlp`]: per layer, `W` as
/// `in × out` row-major, then `b`) as PyTorch-named tensors: `(name,
/// [rows, cols] or [len], values)`. An `Mlp` holds exactly as many
/// parameters as its dims want, so the slices below are in bounds.
pub fn named(net: &Mlp) -> Vec<(String, Vec<usize>, Vec<f32>)> {
    let (d, params) = (net.dims(), net.params());
    let mut out = Vec::with_capacity(6);
    let mut off = 0;
    for k in 0..3 {
        let (i, o) = (d[k], d[k + 1]);
        let w = &params[off..off + i * o];
        // [out, in]: row j holds the weights into output j.
        let transposed: Vec<f32> = (0..o).flat_map(|j| (0..i).map(move |r| w[r * o + j])).collect();
        out.push((format!("{}.weight", 2 * k), vec![o, i], transposed));
        out.push((format!("{}.bias", 2 * k), vec![o], params[off + i * o..off + i * o + o].to_vec()));
        off += i * o + o;
    }
    out
}

fn metadata(spec: &JobSpec, step: u64, net: &str, actor: bool) -> BTreeMap<String, String> {
    let d = dims(spec, actor);
    let layers = format!(
        "Linear({}, {}) ReLU Linear({}, {}) ReLU Linear({}, {}){}",
        d[0],
        d[1],
        d[1],
        d[2],
        d[2],
        d[3],
        if actor { " Tanh" } else { "" }
    );
    let env = spec.env_config();
    let (m, s) = (&env.merger, &env.sensing);
    let input = if actor {
        "the normalised observation (11 values)"
    } else {
        "the normalised observation (11 values), then the action u in [-1, 1]"
    };
    let normalisation = format!(
        "order p2.d, p2.v, p1.d, p1.v, m.d, m.v, m.a, f1.d, f1.v, f2.d, f2.v; a neighbour's d as (d - m.d) / {}, \
         m.d / {}, every speed / {}, m.a / {} (docs/method.md, section 5)",
        s.radius, s.d_scale, s.v_scale, s.a_scale
    );
    let action = format!("a = {} + {} * u m/s^2", (m.a_max + m.a_min) / 2.0, (m.a_max - m.a_min) / 2.0);
    let pairs = [
        ("format", FORMAT.to_owned()),
        ("spec_version", env!("CARGO_PKG_VERSION").to_owned()),
        ("net", net.to_owned()),
        ("algorithm", spec.ddpg.algorithm.name().to_owned()),
        ("layers", layers),
        ("input", input.to_owned()),
        ("w_j", format!("{:?}", spec.w_j)),
        ("seed", spec.seed.to_string()),
        ("step", step.to_string()),
        ("observation_normalisation", normalisation),
        ("action", action),
    ];
    pairs.into_iter().map(|(k, v)| (k.to_owned(), v)).collect()
}

/// The files of a run's final networks, `(file name, bytes)`, from the
/// checkpoint's nets file of training step `step`.
pub fn pytorch_files(nets: &[u8], spec: &JobSpec, step: u64) -> Result<Vec<(String, Vec<u8>)>, ExportError> {
    let bad = |e: &dyn std::fmt::Display| ExportError::Damaged(e.to_string());
    let tensors = candle_core::safetensors::load_buffer(nets, &Device::Cpu).map_err(|e| bad(&e))?;
    let nets = nets_of(spec);
    let mut files = Vec::with_capacity(nets.len());
    for (net, actor) in nets {
        let d = dims(spec, actor);
        let flat = tensors.get(net).ok_or_else(|| bad(&format!("no tensor `{net}`")))?;
        let params: Vec<f32> = flat.flatten_all().and_then(|t| t.to_vec1()).map_err(|e| bad(&e))?;
        let count = params.len();
        let mlp = Mlp::from_params(d, params)
            .ok_or_else(|| bad(&format!("`{net}` has {count} parameters, not {}", param_count(&d))))?;
        let named = named(&mlp);
        let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = named
            .into_iter()
            .map(|(n, shape, v)| (n, shape, v.iter().flat_map(|x| x.to_le_bytes()).collect()))
            .collect();
        let views = bytes
            .iter()
            .map(|(n, shape, b)| TensorView::new(Dtype::F32, shape.clone(), b).map(|v| (n.clone(), v)))
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| bad(&e))?;
        let file = safetensors::serialize(views, None).map_err(|e| bad(&e))?;
        let file = with_metadata(&file, &metadata(spec, step, net, actor)).ok_or_else(|| bad(&"a header"))?;
        files.push((format!("{net}.safetensors"), file));
    }
    Ok(files)
}

/// `file` (safetensors, no metadata) with `meta` as its `__metadata__`,
/// keys in order. safetensors takes metadata as a `HashMap`, whose order
/// differs between maps, so the same nets downloaded twice would differ
/// in their header's bytes; written so, they are the same bytes every time.
fn with_metadata(file: &[u8], meta: &BTreeMap<String, String>) -> Option<Vec<u8>> {
    let n = usize::try_from(u64::from_le_bytes(file.get(..8)?.try_into().ok()?)).ok()?;
    let (header, data) = (file.get(8..8usize.checked_add(n)?)?, file.get(8 + n..)?);
    // First, as safetensors writes it: `{"__metadata__":{..},` then the
    // tensors' entries as it wrote them (a header of at least one tensor).
    let tensors = header.trim_ascii_end().strip_prefix(b"{").filter(|t| t.len() > 1)?;
    let mut header = b"{\"__metadata__\":".to_vec();
    header.extend_from_slice(&serde_json::to_vec(meta).ok()?);
    header.push(b',');
    header.extend_from_slice(tensors);
    // The format's alignment of the data that follows: 8 bytes.
    header.resize(header.len().next_multiple_of(8), b' ');
    let mut out = Vec::with_capacity(8 + header.len() + data.len());
    out.extend_from_slice(&(header.len() as u64).to_le_bytes());
    out.extend_from_slice(&header);
    out.extend_from_slice(data);
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn named_weights_are_out_by_in_and_give_the_nets_own_output() {
        // A 2 → 3 → 2 → 1 net by hand: W0 = [[1, 2, 3], [4, 5, 6]] (in × out).
        let d: Dims = [2, 3, 2, 1];
        let mut p: Vec<f32> = vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 0.5, 0.25, 0.125];
        p.extend((0..param_count(&d) - p.len()).map(|i| i as f32 * 0.1));
        let named = named(&Mlp::from_params(d, p).unwrap());
        let names: Vec<&str> = named.iter().map(|(n, _, _)| n.as_str()).collect();
        assert_eq!(names, ["0.weight", "0.bias", "2.weight", "2.bias", "4.weight", "4.bias"]);
        assert_eq!((named[0].1.clone(), named[0].2.clone()), (vec![3, 2], vec![1.0, 4.0, 2.0, 5.0, 3.0, 6.0]));
        assert_eq!(named[1].2, [0.5, 0.25, 0.125]);

        // y = W x + b per layer, as PyTorch computes it, against forward_one.
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let net = Mlp::init([STATE_DIM, 64, 64, 1], 3e-3, &mut rng);
        let named = self::named(&net);
        let x: Vec<f32> = (0..STATE_DIM).map(|i| 0.1 * i as f32 - 0.4).collect();
        let mut h = x.clone();
        for k in 0..3 {
            let (shape, w, b) = (&named[2 * k].1, &named[2 * k].2, &named[2 * k + 1].2);
            h = (0..shape[0])
                .map(|j| {
                    let y = b[j] + (0..shape[1]).map(|i| w[j * shape[1] + i] * h[i]).sum::<f32>();
                    if k < 2 {
                        y.max(0.0)
                    } else {
                        y
                    }
                })
                .collect();
        }
        let mut own = [0f32];
        net.forward_one(&x, &mut own);
        assert!((h[0] - own[0]).abs() <= 1e-6 * own[0].abs().max(1.0), "{} vs {}", h[0], own[0]);
    }

    #[test]
    fn a_td3_run_exports_its_second_critic_too() {
        let mut spec = JobSpec { train_steps: 300, test_steps: 10, checkpoint_every: 300, ..JobSpec::study(0.0, 2) };
        spec.ddpg.algorithm = Algorithm::Td3;
        let dir = tempfile::tempdir().unwrap();
        crate::run_job(&spec, Some(dir.path()), false, &mut |_| {}).unwrap();
        let nets = std::fs::read(dir.path().join(crate::checkpoint::FileKind::Nets { step: 300 }.name())).unwrap();
        let files = pytorch_files(&nets, &spec, 300).unwrap();
        let names: Vec<&str> = files.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(
            names,
            [
                "actor.safetensors",
                "critic.safetensors",
                "actor_target.safetensors",
                "critic_target.safetensors",
                "critic2.safetensors",
                "critic2_target.safetensors"
            ]
        );
        let (_, meta) = safetensors::SafeTensors::read_metadata(&files[4].1).unwrap();
        let meta = meta.metadata().clone().unwrap();
        assert_eq!((meta["net"].as_str(), meta["algorithm"].as_str()), ("critic2", "td3"));
        // The two critics are two nets, not one written twice.
        assert_ne!(files[1].1, files[4].1);
        // The same nets are the same bytes every time (each map of
        // metadata would order its keys its own way).
        assert_eq!(pytorch_files(&nets, &spec, 300).unwrap(), files);
        let header = String::from_utf8_lossy(&files[0].1[8..40]).into_owned();
        assert!(header.starts_with(r#"{"__metadata__":{"action":"a = "#), "keys in order: {header}");
        let read = safetensors::SafeTensors::deserialize(&files[0].1).unwrap();
        assert_eq!(read.tensor("4.bias").unwrap().shape(), [1]);
        let (agent, _) = crate::checkpoint::load(dir.path()).unwrap();
        let twin = agent.twin.expect("a TD3 checkpoint restores its twin");
        assert_eq!(named(&twin.critic)[0].2.len(), 64 * (STATE_DIM + 1));
        // A DDPG spec exports the four nets it has.
        assert_eq!(nets_of(&JobSpec::study(0.0, 1)).len(), 4);
    }

    #[test]
    fn a_damaged_nets_file_is_refused() {
        let spec = JobSpec::study(0.0, 1);
        assert!(matches!(pytorch_files(b"not safetensors", &spec, 0), Err(ExportError::Damaged(_))));
    }
}
