//! The process-level SIL loop (`evpilot_hil::process`) with this crate's binary in it: the companion
//! flies the simulator in lockstep — events, state and ticks over UDP, MSP over a PTY to the
//! simulated flight controller — and must fly the same flight as the in-process loop with the same
//! blob, camera seed and flight controller, which never leaves the process.

use evpilot_core::blob::Blob;
use evpilot_core::flight_log::{self, SetpointKind};
use evpilot_hil::blob_pilot::BlobPilot;
use evpilot_hil::closed_loop::fly_msp_events;
use evpilot_hil::link::LinkFaults;
use evpilot_hil::process::{ProcessSetup, fly_process};
use evpilot_sim::observation::{CMD_BODY, HEIGHT, OMEGA_BODY, PREV_ACTION};
use evpilot_sim::{EnvModel, SimConfig, testset};

const GOLDEN_BLOB: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../core/tests/golden/tiny-student.evb");

#[test]
fn the_companion_in_the_loop_flies_the_in_process_flight() {
    // The golden student reads 12×16×4 stacks: a 48×36 camera downsampled by 3, two bins.
    let mut cfg = SimConfig::default();
    cfg.camera.width_px = 48;
    cfg.camera.height_px = 36;
    cfg.camera.downsample = 3;
    cfg.camera.bins = 2;
    let model = EnvModel::new(cfg).unwrap();
    let t = testset::test_forests()[0];
    let camera_seed = 7;

    let bytes = std::fs::read(GOLDEN_BLOB).unwrap();
    let blob = Blob::parse(&bytes).unwrap();
    let mut arena = vec![0i8; blob.arena_len];
    // Command, previous action, then the full state (height, rotation, velocity, body rates).
    let vector = (CMD_BODY..CMD_BODY + 3).chain(PREV_ACTION..PREV_ACTION + 4).chain(HEIGHT..OMEGA_BODY + 3).collect();
    let mut pilot = BlobPilot::new(blob, &mut arena, model.quad.scaling, vector).unwrap();
    let reference =
        fly_msp_events(&model, testset::scenario(&model, &t), LinkFaults::default(), 1, camera_seed, &mut pilot)
            .unwrap();

    let work_dir = std::env::temp_dir().join(format!("evpilot-process-sil-{}", std::process::id()));
    let setup = ProcessSetup {
        companion: env!("CARGO_BIN_EXE_evpilot-companion").into(),
        blob: GOLDEN_BLOB.into(),
        state_inputs: "full".into(),
        work_dir: work_dir.clone(),
        real_time: false,
    };
    let p = fly_process(&model, testset::scenario(&model, &t), camera_seed, &setup).unwrap();
    let run = &p.run;
    assert_eq!(run.frames_bad, 0);
    assert_eq!(run.stats.done, reference.stats.done, "{:?} vs {:?}", run.stats, reference.stats);
    let (a, b) = (run.samples.len(), reference.samples.len());
    assert_eq!(a, b, "steps");
    // Same stacks, same blob, same previous-action rule, same FC: the same trajectory (the f32 state
    // on the wire could flip a rare rounding of an input; it does not here).
    let worst = run
        .samples
        .iter()
        .zip(&reference.samples)
        .map(|(x, y)| x.pos_world_m.iter().zip(&y.pos_world_m).map(|(p, q)| (p - q).abs()).fold(0.0, f64::max))
        .fold(0.0, f64::max);
    assert!(worst < 1e-6, "trajectories {worst} m apart");

    // The companion's flight log: one record per tick, the policy flying.
    let log = std::fs::read(&p.log).unwrap();
    let records: Vec<_> = flight_log::records(&log).map(Result::unwrap).collect();
    // The first tick (vehicle held) and one after each step but the last.
    assert_eq!(records.len(), run.samples.len());
    assert!(
        records.iter().all(|r| r.setpoint == SetpointKind::Policy),
        "fresh lockstep inputs never trip the failsafe"
    );
    assert!(records.iter().skip(1).all(|r| r.events > 0 || r.step < 2));
    // The end of the stream lets it print its summary and exit by itself.
    assert!(
        p.companion_output.contains(&format!("{} periods, 0 deadline misses", records.len())),
        "{}",
        p.companion_output
    );
    std::fs::remove_dir_all(&work_dir).unwrap();
}
