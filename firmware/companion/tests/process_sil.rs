//! The process-level SIL loop (`evpilot_hil::process`) with this crate's binary in it: the companion
//! flies the simulator in lockstep — events, state and ticks over UDP, MSP over a PTY to the
//! simulated flight controller — and must fly the same flight as the in-process loop with the same
//! blob, camera seed and flight controller, which never leaves the process.

use std::io::{BufRead, BufReader};
use std::net::UdpSocket;
use std::process::{Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use evpilot_core::blob::Blob;
use evpilot_core::failsafe::Fault;
use evpilot_core::flight_log::{self, FLAG_STATE_VALID, LogRecord, SetpointKind};
use evpilot_core::wire::{EventRecord, StateDatagram, encode_event_record};
use evpilot_hil::blob_pilot::BlobPilot;
use evpilot_hil::closed_loop::fly_msp_events;
use evpilot_hil::fault_check::{Expected, Verdict};
use evpilot_hil::fc::FcMode;
use evpilot_hil::fc_config::FcSettings;
use evpilot_hil::link::LinkFaults;
use evpilot_hil::mav_fc::MavFcMode;
use evpilot_hil::process::{
    EventDelay, FcProtocol, ProcessFaults, ProcessRun, ProcessSetup, companion_config, fly_process, free_udp_port,
};
use evpilot_sim::forest::Forest;
use evpilot_sim::observation::{CMD_BODY, HEIGHT, OMEGA_BODY, PREV_ACTION};
use evpilot_sim::{DoneReason, EnvModel, Scenario, SimConfig, testset};

const GOLDEN_BLOB: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../core/tests/golden/tiny-student.evb");

/// The golden student reads 12×16×4 stacks: a 48×36 camera downsampled by 3, two bins.
fn golden_model() -> EnvModel {
    let mut cfg = SimConfig::default();
    cfg.camera.width_px = 48;
    cfg.camera.height_px = 36;
    cfg.camera.downsample = 3;
    cfg.camera.bins = 2;
    EnvModel::new(cfg).unwrap()
}

/// This crate's binary flying the golden blob in `work_dir` (as fast as it answers).
fn setup(name: &str, faults: ProcessFaults, protocol: FcProtocol) -> ProcessSetup {
    ProcessSetup {
        companion: env!("CARGO_BIN_EXE_evpilot-companion").into(),
        blob: GOLDEN_BLOB.into(),
        state_inputs: "full".into(),
        work_dir: std::env::temp_dir().join(format!("evpilot-process-{name}-{}", std::process::id())),
        real_time: false,
        faults,
        protocol,
        fc: FcSettings::default(),
    }
}

fn fly_with(model: &EnvModel, name: &str, faults: ProcessFaults, protocol: FcProtocol) -> (ProcessRun, Vec<LogRecord>) {
    let setup = setup(name, faults, protocol);
    // The middle of an empty box: the random golden student has room to misbehave before the fault.
    let scenario = Scenario {
        forest: Forest::from_trees(&model.cfg.world, Vec::new()),
        start_pos_world_m: [50.0, 50.0, 3.0],
        command_world_mps: [5.0, 0.0, 0.0],
    };
    let p = fly_process(model, scenario, 7, &setup).unwrap();
    let records = flight_log::records(&std::fs::read(&p.log).unwrap()).map(Result::unwrap).collect();
    std::fs::remove_dir_all(&setup.work_dir).unwrap();
    (p, records)
}

/// Stale events, stale state: the companion's failsafe takes over in the period the input's age
/// passes 60 ms, and the vehicle, levelled, comes down inside the box (no tree, wall or ceiling).
#[test]
fn a_frozen_camera_or_stale_state_engages_the_companions_failsafe_in_time() {
    let model = golden_model();
    let cases = [
        ("frozen", ProcessFaults { freeze_camera_at_ms: Some(100), ..ProcessFaults::default() }, Fault::StaleEvents),
        ("nostate", ProcessFaults { stop_state_at_ms: Some(100), ..ProcessFaults::default() }, Fault::StaleState),
        // Every datagram from 100 ms on three periods late: the data is stale though datagrams arrive.
        (
            "delayed",
            ProcessFaults {
                delay_events: Some(EventDelay { from_ms: 100, periods: 3, prob: 1.0 }),
                ..ProcessFaults::default()
            },
            Fault::StaleEvents,
        ),
    ];
    for (name, faults, fault) in cases {
        let (p, records) = fly_with(&model, name, faults, FcProtocol::Msp);
        let age = |r: &LogRecord| if fault == Fault::StaleEvents { r.events_age_ms } else { r.state_age_ms };
        let first =
            records.iter().position(|r| r.fault == Some(fault)).unwrap_or_else(|| panic!("{name}: no {fault:?}"));
        assert!(records[..first].iter().all(|r| r.setpoint == SetpointKind::Policy), "{name}");
        assert!(
            age(&records[first]) > 60 && age(&records[first]) <= 80,
            "{name}: engaged at age {}",
            age(&records[first])
        );
        assert!(records[first - 1].fault.is_none() && age(&records[first - 1]) <= 60, "{name}: not one period late");
        // Level at hover thrust, descend after 1 s, disarm after 5 more; the policy never flies again.
        let kinds: Vec<_> = records[first..].iter().map(|r| r.setpoint).collect();
        assert!(kinds.iter().all(|&k| k != SetpointKind::Policy), "{name}");
        assert!(kinds.windows(2).all(|w| w[0] == w[1] || (w[0], w[1]) == (SetpointKind::Level, SetpointKind::Disarm)));
        let done = p.run.stats.done;
        assert!(matches!(done, Some(DoneReason::Ground | DoneReason::TimeLimit)), "{name}: {done:?}");
        assert!(p.run.fc_modes.iter().all(|&m| m == FcMode::Rc), "{name}: the FC link stays up");
        // The CLI's pass criterion agrees (`evpilot sil --process --freeze-camera-at-ms …`).
        let verdict = judge(&faults, FcProtocol::Msp, &p, &records);
        assert!(verdict.passed, "{name}: {verdict:?}");
    }
}

/// The verdict of `evpilot_hil::fault_check` on a process-level flight with `faults`.
fn judge(faults: &ProcessFaults, protocol: FcProtocol, p: &ProcessRun, records: &[LogRecord]) -> Verdict {
    Expected::of_process(faults, protocol, &FcSettings::default(), 20).judge(
        &p.run,
        records,
        (&p.mav_modes, &p.events_on_time),
        20,
    )
}

/// A cut serial link: the flight controller's own signal-loss failsafe levels within a period of its
/// 150 ms, disarms 1.5 s later, and the vehicle falls inside the box.
#[test]
fn a_cut_link_engages_the_flight_controllers_failsafe_in_time() {
    let model = golden_model();
    let faults = ProcessFaults { cut_link_at_ms: Some(100), ..ProcessFaults::default() };
    let (p, records) = fly_with(&model, "cut", faults, FcProtocol::Msp);
    let verdict = judge(&faults, FcProtocol::Msp, &p, &records);
    assert!(verdict.passed && verdict.engaged_after_ms.is_some_and(|d| d <= 190), "{verdict:?}");
    let modes = &p.run.fc_modes;
    let stage1 = modes.iter().position(|&m| m == FcMode::FailsafeStage1).expect("stage 1") as u32 * 20;
    assert!((100 + 150 - 20..=100 + 150 + 20).contains(&stage1), "stage 1 at {stage1} ms");
    // Stage 1 descends at 90 % of hover thrust; the ground may come before the 1.5 s of stage 2.
    if let Some(k) = modes.iter().position(|&m| m == FcMode::FailsafeStage2) {
        let stage2 = k as u32 * 20;
        assert!((stage1 + 1500..=stage1 + 1520).contains(&stage2), "stage 2 at {stage2} ms");
    }
    assert_eq!(p.run.stats.done, Some(DoneReason::Ground), "{:?}", p.run.stats);
}

/// The policy flew every period, and the FC never left RC mode.
fn assert_no_failsafe(p: &ProcessRun, records: &[LogRecord]) {
    let failsafe: Vec<_> = records
        .iter()
        .filter(|r| r.setpoint != SetpointKind::Policy)
        .map(|r| (r.step, r.fault, r.events_age_ms))
        .collect();
    assert!(failsafe.is_empty(), "no failsafe: {failsafe:?}");
    assert!(p.run.fc_modes.iter().all(|&m| m == FcMode::Rc));
}

/// One event datagram in ten lost: isolated empty windows never trip the failsafe.
#[test]
fn dropped_event_datagrams_are_harmless() {
    let model = golden_model();
    let (p, records) = fly_with(
        &model,
        "drop",
        ProcessFaults { drop_events_prob: 0.1, seed: 3, ..ProcessFaults::default() },
        FcProtocol::Msp,
    );
    assert!(records.iter().any(|r| r.events == 0 && r.step > 1), "some windows lost their events");
    assert_no_failsafe(&p, &records);
    let faults = ProcessFaults { drop_events_prob: 0.1, seed: 3, ..ProcessFaults::default() };
    assert!(judge(&faults, FcProtocol::Msp, &p, &records).passed);
    // Judged as a frozen camera, the same flight fails: no failsafe engaged.
    let frozen = ProcessFaults { freeze_camera_at_ms: Some(100), ..ProcessFaults::default() };
    assert!(!judge(&frozen, FcProtocol::Msp, &p, &records).passed);
}

/// Latency jitter: one period in ten has its datagrams arrive a period late. The late events are
/// rejected (they belong to a past window), and the isolated gaps never trip the failsafe.
#[test]
fn event_datagrams_a_period_late_now_and_then_are_harmless() {
    let model = golden_model();
    let jitter = EventDelay { from_ms: 0, periods: 1, prob: 0.1 };
    let (p, records) = fly_with(
        &model,
        "jitter",
        ProcessFaults { delay_events: Some(jitter), seed: 5, ..ProcessFaults::default() },
        FcProtocol::Msp,
    );
    assert!(records.iter().any(|r| r.events_rejected > 0), "some windows received late events");
    assert_no_failsafe(&p, &records);
}

/// Over MAVLink the flight controller streams the state: the companion flies on it (its log holds
/// the simulator's positions), and when the link is cut it levels and the FC lands after its
/// offboard-loss time.
#[test]
fn over_mavlink_the_companion_flies_on_the_fcs_state_and_a_cut_link_lands() {
    let model = golden_model();
    let (p, records) = fly_with(&model, "mav", ProcessFaults::default(), FcProtocol::Mavlink);
    assert_eq!(p.run.frames_bad, 0);
    assert!(p.mav_modes.iter().all(|&m| m == MavFcMode::Offboard), "{:?}", p.mav_modes);
    assert!(records.iter().skip(1).all(|r| r.setpoint == SetpointKind::Policy));
    // Record k+1 saw the state after step k (f32 on the wire).
    for (r, s) in records[1..].iter().zip(&p.run.samples) {
        let d = r.pos_world_m.iter().zip(&s.pos_world_m).map(|(a, b)| (f64::from(*a) - b).abs()).fold(0.0, f64::max);
        assert!(d < 1e-4, "step {}: {d} m", r.step);
    }
    // The camera freezes at 40 ms: the companion sends the level attitude, and the FC holds it when
    // the link is cut at 300 ms, until its 1 s offboard loss; then it lands.
    let faults = ProcessFaults { freeze_camera_at_ms: Some(40), cut_link_at_ms: Some(300), ..ProcessFaults::default() };
    let (p, records) = fly_with(&model, "mavcut", faults, FcProtocol::Mavlink);
    let level = records.iter().position(|r| r.fault == Some(Fault::StaleEvents)).expect("the camera froze");
    assert!(records[level..].iter().all(|r| r.setpoint == SetpointKind::Level));
    let land = p.mav_modes.iter().position(|&m| m == MavFcMode::Land).expect("the FC lands") as u32 * 20;
    assert!((300 + 1000 - 20..=300 + 1000 + 20).contains(&land), "land at {land} ms");
    assert!(p.mav_modes[..land as usize / 20].iter().all(|&m| m == MavFcMode::Offboard));
    assert_eq!(p.run.stats.done, Some(DoneReason::Ground), "{:?}", p.run.stats);
}

#[test]
fn the_companion_in_the_loop_flies_the_in_process_flight() {
    let model = golden_model();
    let t = testset::test_forests()[0];
    let camera_seed = 7;

    let bytes = std::fs::read(GOLDEN_BLOB).unwrap();
    let blob = Blob::parse(&bytes).unwrap();
    let mut arena = vec![0i8; blob.arena_len];
    // Command, previous action, then the full state (height, rotation, velocity, body rates).
    let vector = (CMD_BODY..CMD_BODY + 3).chain(PREV_ACTION..PREV_ACTION + 4).chain(HEIGHT..OMEGA_BODY + 3).collect();
    let mut pilot = BlobPilot::new(blob, &mut arena, model.quad.scaling, vector).unwrap();
    let reference = fly_msp_events(
        &model,
        &FcSettings::default(),
        testset::scenario(&model, &t),
        LinkFaults::default(),
        1,
        camera_seed,
        &mut pilot,
    )
    .unwrap();

    let setup = setup("equal", ProcessFaults::default(), FcProtocol::Msp);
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
    // The in-process loop logs the same periods as the companion: same stacks, state, actions and
    // RC channels (the timing fields aside).
    assert_eq!(reference.log.len(), records.len());
    for (mine, theirs) in reference.log.iter().zip(&records) {
        let same = |x: &LogRecord| (x.t_ms, x.step, x.events, x.pos_world_m, x.vel_world_mps, x.action, x.rc_us);
        assert_eq!(same(mine), same(theirs), "step {}", mine.step);
        let rpy = mine.rpy_rad.iter().zip(&theirs.rpy_rad).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
        assert!(rpy < 1e-5, "step {}: attitude {rpy} rad apart", mine.step);
    }
    // The end of the stream lets it print its summary and exit by itself.
    assert!(
        p.companion_output.starts_with(&format!("{} periods, ", records.len())),
        "{} records: {}",
        records.len(),
        p.companion_output
    );
    std::fs::remove_dir_all(&setup.work_dir).unwrap();
}

/// A first tick can reach the companion before its state socket is bound, the state datagram sent
/// with it lost. The simulator repeats that tick until answered, and the companion flies its first
/// window on the first repeat that finds a state, as it flies every later one.
#[test]
fn a_first_tick_without_a_state_waits_for_its_repeat() {
    let model = golden_model();
    let dir = std::env::temp_dir().join(format!("evpilot-process-nostate-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let ports = (free_udp_port().unwrap(), free_udp_port().unwrap());
    let (fc, _) = FcSettings::default().msp(&model);
    let cfg = companion_config(&model, &fc, FcProtocol::Msp, "full", ports, "/nonexistent/fc");
    std::fs::write(dir.join("companion.toml"), cfg).unwrap();
    let log = dir.join("flight.evlog");
    let mut child = Command::new(env!("CARGO_BIN_EXE_evpilot-companion"))
        .args(["--dry-run", "--config"])
        .arg(dir.join("companion.toml"))
        .arg("--blob")
        .arg(GOLDEN_BLOB)
        .arg("--log")
        .arg(&log)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Its sockets are bound once it says it is flying.
    let stderr = BufReader::new(child.stderr.take().unwrap());
    let (said, lines) = mpsc::channel();
    std::thread::spawn(move || stderr.lines().map_while(Result::ok).for_each(|l| drop(said.send(l))));
    let start = Instant::now();
    while !lines.recv_timeout(Duration::from_secs(30)).unwrap().contains("flying") {
        assert!(start.elapsed() < Duration::from_secs(30), "the companion never started");
    }

    let tx = UdpSocket::bind("127.0.0.1:0").unwrap();
    let (events_to, state_to) = (format!("127.0.0.1:{}", ports.0), format!("127.0.0.1:{}", ports.1));
    let state = |t_us: u64| StateDatagram {
        t_us,
        pos_world_m: [10.0, 50.0, 3.0],
        q_world_body: [1.0, 0.0, 0.0, 0.0],
        vel_world_mps: [0.0; 3],
        omega_body_rad_s: [0.0; 3],
    };
    // A period with no events: an empty datagram, then the tick.
    let tick = |t_us: u64| {
        tx.send_to(&[], &events_to).unwrap();
        tx.send_to(&encode_event_record(&EventRecord::Tick(t_us)), &events_to).unwrap();
        std::thread::sleep(Duration::from_millis(20));
    };
    (0..3).for_each(|_| tick(20_000));
    for t_us in [20_000, 40_000] {
        tx.send_to(&state(t_us).encode(), &state_to).unwrap();
        tick(t_us);
    }
    tx.send_to(&encode_event_record(&EventRecord::End), &events_to).unwrap();
    assert!(child.wait().unwrap().success());

    let bytes = std::fs::read(&log).unwrap();
    let records: Vec<_> = flight_log::records(&bytes).map(Result::unwrap).collect();
    let seen: Vec<_> = records.iter().map(|r| (r.t_ms, r.flags & FLAG_STATE_VALID != 0, r.setpoint)).collect();
    assert_eq!(seen, [(20, true, SetpointKind::Policy), (40, true, SetpointKind::Policy)]);
    std::fs::remove_dir_all(&dir).unwrap();
}
