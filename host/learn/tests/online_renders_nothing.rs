//! The online stage renders no event: the process-wide frame counter of the renderer stays at zero
//! through a whole online run (this binary holds only this test, so nothing else renders meanwhile).

use evpilot_learn::online::{self, OnlineConfig};
use evpilot_learn::ppo::{Ppo, PpoConfig};
use evpilot_learn::sgdr::Schedule;
use evpilot_learn::student::StudentConfig;
use evpilot_learn::student_model::{MapScales, Student, StudentShapes};
use evpilot_sim::render::frames_rendered;
use evpilot_sim::{EnvModel, SimConfig};

#[test]
fn an_online_run_renders_no_frame() {
    let dir = std::env::temp_dir().join(format!("evpilot-online-norender-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let model = EnvModel::new(SimConfig::default()).unwrap();
    let ppo = PpoConfig { hidden: vec![8], n_envs: 1, rollout_steps: 1, minibatches: 1, ..Default::default() };
    let teacher = Ppo::new(ppo, model.obs_dim(), &model.hover_action()).unwrap().policy().unwrap();
    let cfg =
        StudentConfig { width_mult: 0.25, stages: 2, conv_gru_after: vec![2], feature_dim: 8, ..Default::default() };
    let shapes = StudentShapes { events_hwc: [12, 16, 2], obs_dim: 33, band_len: 24, distance_bins: 10 };
    let norm = Student::fit_obs_norm(&[0.5; 33], 33);
    let scales = MapScales { band_m: 1.0, distance_m: 1.0 };
    let student = Student::new(&cfg, shapes, norm, scales, 1, tch::Device::Cpu).unwrap();
    let path = dir.join("offline.safetensors");
    student.checkpoint().save(&path).unwrap();
    let online = OnlineConfig {
        rounds: 2,
        n_envs: 4,
        rollout_steps: 20,
        updates_per_round: 2,
        batch_size: 8,
        offline_align: false,
        lr: Schedule::Constant { lr: 1e-3 },
        ..OnlineConfig::default()
    };
    let before = frames_rendered();
    let mut steps = 0;
    let out = dir.join("online");
    online::train(&model, &teacher, &path, None, &online, 1, &out, false, &mut |r| steps = r.env_steps).unwrap();
    assert_eq!(steps, 160, "the run flew");
    assert_eq!((before, frames_rendered()), (0, 0), "no frame rendered during the online stage");
    std::fs::remove_dir_all(dir).unwrap();
}
