//! The trained state teacher as a deployable policy: the policy-mean MLP and its observation
//! statistics, loaded from a PPO checkpoint and run in plain Rust (deterministic: the mean action).

use std::path::Path;

use evpilot_sim::{Env, Policy};

use crate::checkpoint::Checkpoint;
use crate::error::LearnError;
use crate::mlp::{MlpSpec, MlpWeights};
use crate::normalize::RunningNorm;

/// `format` metadata of teacher checkpoints.
pub const FORMAT: &str = "evpilot-teacher-v1";

/// The teacher policy: `action = actor(normalise(obs))`.
#[derive(Clone, Debug)]
pub struct TeacherPolicy {
    actor: MlpWeights,
    norm: RunningNorm,
    obs: Vec<f32>,
    scratch: Vec<f32>,
}

impl TeacherPolicy {
    /// A policy from actor weights and observation statistics of the same width.
    pub fn new(actor: MlpWeights, norm: RunningNorm) -> Result<Self, LearnError> {
        let spec = actor.spec();
        if spec.input != norm.dim() || spec.output != 4 {
            return Err(LearnError::ObservationSize { policy: spec.input, env: norm.dim() });
        }
        let scratch = vec![0.0; 2 * spec.max_width()];
        Ok(Self { obs: vec![0.0; spec.input], actor, norm, scratch })
    }

    /// Loads the teacher of a checkpoint written by `evpilot teacher`.
    pub fn load(path: &Path) -> Result<Self, LearnError> {
        let c = Checkpoint::load(path)?;
        let format = c.meta(path, "format")?;
        if format != FORMAT {
            return Err(LearnError::Checkpoint {
                path: path.to_path_buf(),
                why: format!("format is `{format}`, expected `{FORMAT}` (a teacher checkpoint)"),
            });
        }
        let spec = actor_spec(&c, path)?;
        let actor = MlpWeights::from_named(&spec, "actor", |n| c.f32s(n))?;
        Self::new(actor, get_norm(&c, "obs_norm")?)
    }

    /// Observation values the policy takes.
    pub fn obs_dim(&self) -> usize {
        self.actor.spec().input
    }

    /// Errors unless `env_obs_dim` matches the policy's input.
    pub fn check_obs_dim(&self, env_obs_dim: usize) -> Result<(), LearnError> {
        if env_obs_dim == self.obs_dim() {
            Ok(())
        } else {
            Err(LearnError::ObservationSize { policy: self.obs_dim(), env: env_obs_dim })
        }
    }

    /// The action for a raw observation.
    pub fn action(&mut self, obs: &[f32]) -> [f32; 4] {
        self.obs.copy_from_slice(obs);
        self.norm.apply(&mut self.obs);
        let mut out = [0.0f32; 4];
        self.actor.forward(&self.obs, &mut self.scratch, &mut out);
        out
    }
}

impl Policy for TeacherPolicy {
    /// Stateless (a feed-forward MLP).
    fn reset(&mut self) {}
    fn act(&mut self, env: &Env) -> [f32; 4] {
        self.action(env.observation())
    }
}

/// The actor spec stored in a checkpoint's metadata.
pub fn actor_spec(c: &Checkpoint, path: &Path) -> Result<MlpSpec, LearnError> {
    toml::from_str(c.meta(path, "actor")?)
        .map_err(|e| LearnError::Checkpoint { path: path.to_path_buf(), why: format!("bad `actor` spec: {e}") })
}

/// Stores `norm` as `{prefix}.mean`, `.var`, `.count_clip` (f64).
pub fn put_norm(c: &mut Checkpoint, prefix: &str, norm: &RunningNorm) {
    c.put_f64(format!("{prefix}.mean"), norm.mean.clone());
    c.put_f64(format!("{prefix}.var"), norm.var.clone());
    c.put_f64(format!("{prefix}.count_clip"), vec![norm.count, norm.clip]);
}

/// Reads what [`put_norm`] stored.
pub fn get_norm(c: &Checkpoint, prefix: &str) -> Result<RunningNorm, LearnError> {
    let mean = c.f64s(&format!("{prefix}.mean"))?;
    let var = c.f64s(&format!("{prefix}.var"))?;
    let cc = c.f64s(&format!("{prefix}.count_clip"))?;
    if var.len() != mean.len() || cc.len() != 2 {
        return Err(LearnError::Shape { name: format!("{prefix}.var"), expected: mean.len(), got: var.len() });
    }
    Ok(RunningNorm { mean, var, count: cc[0], clip: cc[1] })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ppo::{Ppo, PpoConfig};
    use evpilot_sim::{EnvModel, SimConfig};

    fn tmp(name: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("evpilot-teacher-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    fn fresh(obs_dim: usize) -> Ppo {
        let cfg = PpoConfig { hidden: vec![16, 16], n_envs: 2, rollout_steps: 4, minibatches: 1, ..Default::default() };
        let mut ppo = Ppo::new(cfg, obs_dim, &[0.1, 0.0, 0.0, 0.0]).unwrap();
        ppo.obs_norm.update(&(0..obs_dim * 3).map(|i| (i % 7) as f32).collect::<Vec<_>>());
        ppo
    }

    #[test]
    fn save_then_load_gives_identical_actions() {
        let model = EnvModel::new(SimConfig::default()).unwrap();
        let ppo = fresh(model.obs_dim());
        let dir = tmp("roundtrip");
        let path = dir.join("t.safetensors");
        ppo.checkpoint().unwrap().save(&path).unwrap();
        let mut a = ppo.policy().unwrap();
        let mut b = TeacherPolicy::load(&path).unwrap();
        let obs: Vec<f32> = (0..model.obs_dim()).map(|i| (i as f32 * 0.37).sin() * 3.0).collect();
        assert_eq!(a.action(&obs), b.action(&obs));
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn bad_paths_and_mismatched_observations_are_clear_errors() {
        let dir = tmp("errors");
        let missing = TeacherPolicy::load(&dir.join("nope.safetensors")).unwrap_err().to_string();
        assert!(missing.contains("nope.safetensors"), "{missing}");
        let mut cfg = SimConfig::default();
        cfg.sensor.n_bins = 12;
        let model = EnvModel::new(cfg).unwrap();
        let path = dir.join("narrow.safetensors");
        fresh(33).checkpoint().unwrap().save(&path).unwrap();
        let policy = TeacherPolicy::load(&path).unwrap();
        let err = policy.check_obs_dim(model.obs_dim()).unwrap_err().to_string();
        assert!(err.contains("33") && err.contains(&model.obs_dim().to_string()), "{err}");
        let mut other = Checkpoint::load(&path).unwrap();
        other.metadata.insert("format".into(), "something-else".into());
        other.save(&path).unwrap();
        let err = TeacherPolicy::load(&path).unwrap_err().to_string();
        assert!(err.contains("teacher checkpoint"), "{err}");
        std::fs::remove_dir_all(dir).unwrap();
    }
}
