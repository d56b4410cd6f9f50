//! The process-level closed loop: the real `evpilot-companion` binary flies the simulator. The
//! harness is its world — it renders the event camera and sends each step's events and a lockstep
//! tick over UDP (`evpilot_core::wire`), and plays the flight controller on the other end of a
//! pseudo-terminal: Betaflight over MSP ([`SimulatedFc`]; it acknowledges every frame, and the state
//! goes over UDP) or PX4 over MAVLink ([`SimulatedMavFc`]; it streams `ATTITUDE` and
//! `LOCAL_POSITION_NED` as the state).
//!
//! Lockstep: the companion steps on each tick, on the stack of the window the tick closes, so it sees
//! exactly the stacks of the in-process loop ([`crate::closed_loop::fly_msp_events`]); its command
//! flies the next step. With `real_time`, the harness holds 50 Hz on the wall clock and counts the
//! steps whose round trip (events out → frame back) overran the control period.
//!
//! The vehicle is held in place until the companion answers the first tick, which the harness repeats
//! until then (the companion ignores ticks that are not later than the last).

use std::io::{Read, Write};
use std::net::UdpSocket;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

use evpilot_core::ActionScaling;
use evpilot_core::event_stack::{Event, EventStackSpec};
use evpilot_core::mav::{MAX_FRAME_LEN, MavEndpoint, MavMessage};
use evpilot_core::msp::{Direction, Frame, MSP_SET_RAW_RC, Version};
use evpilot_core::wire::{EventRecord, StateDatagram, encode_event_record};
use evpilot_sim::dynamics::{Ctbr, QuadState};
use evpilot_sim::events::camera_rig::EventCamera;
use evpilot_sim::math::Vec3;
use evpilot_sim::trajectory::Sample;
use evpilot_sim::{Env, EnvModel, Scenario};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serialport::{SerialPort, TTYPort};

use crate::HilError;
use crate::closed_loop::{ClosedLoopRun, applied_action, fly_period};
use crate::fc::{FcConfig, FcMode, SimulatedFc};
use crate::fc_config::FcSettings;
use crate::mav_fc::{MavFcMode, SimulatedMavFc};
use crate::rate_pid::InnerLoop;
use mavlink::dialects::common::{
    ATTITUDE_DATA, HEARTBEAT_DATA, LOCAL_POSITION_NED_DATA, MavAutopilot, MavModeFlag, MavState, MavType,
};

/// Records per event datagram (under the 65,507-byte UDP limit).
const RECORDS_PER_DATAGRAM: usize = 4000;
/// How long the companion may take to send its first frame.
const STARTUP_TIMEOUT: Duration = Duration::from_secs(30);
/// How long the companion may take to exit after the end of the stream (then it is killed).
const EXIT_TIMEOUT: Duration = Duration::from_secs(5);
/// In real time, how long the harness waits for the answer to a tick before flying on without it.
const ANSWER_TIMEOUT: Duration = Duration::from_millis(500);
/// Without real time, the longest wait for an answer before the loop fails (lockstep never flies on
/// without one, so a loaded machine changes nothing but the wall time).
const LOCKSTEP_TIMEOUT: Duration = Duration::from_secs(20);

/// What the process-level loop runs and where it writes.
#[derive(Clone, Debug)]
pub struct ProcessSetup {
    /// The `evpilot-companion` binary.
    pub companion: PathBuf,
    /// The weight blob it flies.
    pub blob: PathBuf,
    /// The blob's state inputs, as `companion.toml` names them (`none`, `no_velocities`, …, `full`).
    pub state_inputs: String,
    /// Directory for the companion's config, flight log and output.
    pub work_dir: PathBuf,
    /// Hold the control rate on the wall clock (else step as fast as the companion answers).
    pub real_time: bool,
    /// Faults to inject.
    pub faults: ProcessFaults,
    /// The protocol to the flight controller (MAVLink: the FC also streams the state).
    pub protocol: FcProtocol,
    /// The flight controller's settings.
    pub fc: FcSettings,
}

/// The flight controller the companion talks to.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum FcProtocol {
    /// Betaflight-style over MSP; the harness sends the state over UDP.
    #[default]
    Msp,
    /// PX4-style over MAVLink; the FC streams `ATTITUDE` and `LOCAL_POSITION_NED`.
    Mavlink,
}

/// Seeded faults of the process-level loop, from the first step flown on (times since then, ms).
/// The lockstep ticks themselves are never lost: they are the simulator's clock, not a sensor.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ProcessFaults {
    /// Probability that an event datagram is lost.
    pub drop_events_prob: f64,
    /// From then on the camera delivers nothing (frozen).
    pub freeze_camera_at_ms: Option<u32>,
    /// From then on no state is sent.
    pub stop_state_at_ms: Option<u32>,
    /// From then on the serial link is cut both ways (nothing read, nothing acknowledged).
    pub cut_link_at_ms: Option<u32>,
    /// Late event datagrams: from then on the camera's datagrams of a period arrive some periods late.
    pub delay_events: Option<EventDelay>,
    /// Seed of the random faults.
    pub seed: u64,
}

/// Event datagrams arriving late (network or driver latency): in lockstep a delay is a whole number
/// of control periods, so the outcome does not depend on the machine's load.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EventDelay {
    /// From this flight time on, ms.
    pub from_ms: u32,
    /// How many periods late a delayed period's datagrams arrive (≥ 1).
    pub periods: u32,
    /// Probability that a period's datagrams are delayed (1: always; less: latency jitter).
    pub prob: f64,
}

/// Result of one process-level flight.
#[derive(Debug)]
pub struct ProcessRun {
    /// The flight; `policy_step_s` holds each step's round trip (tick sent → frame received), s;
    /// `fc_modes` the MSP FC's modes (empty over MAVLink).
    pub run: ClosedLoopRun,
    /// The MAVLink FC's mode after each step (empty over MSP).
    pub mav_modes: Vec<MavFcMode>,
    /// Steps whose round trip overran the control period.
    pub late_steps: usize,
    /// Ticks before the companion's first frame (the vehicle held in place).
    pub hold_steps: usize,
    /// Per step flown: whether any of its event datagrams left on time (not lost, delayed or frozen).
    pub events_on_time: Vec<bool>,
    /// The companion's flight log.
    pub log: PathBuf,
    /// What the companion printed on exit (its timing summary).
    pub companion_output: String,
}

fn io(what: &str) -> impl FnOnce(std::io::Error) -> HilError + '_ {
    move |e| HilError::Process(format!("{what}: {e}"))
}

/// The `companion.toml` the harness runs the companion with: the platform of `model`, the rates and
/// throttle map of the MSP FC `fc`, lockstep UDP events, and MSP (state over UDP) or MAVLink (state
/// from the FC) on `pty`.
pub fn companion_config(
    model: &EnvModel,
    fc: &FcConfig,
    protocol: FcProtocol,
    state_inputs: &str,
    ports: (u16, u16),
    pty: &str,
) -> String {
    let q = &model.quad;
    let cam = &model.cfg.camera;
    let [rx, ry, rz] = q.scaling.rate_max_rad_s;
    let r = &fc.rates;
    let (state, protocol) = match protocol {
        FcProtocol::Msp => (format!("source = \"udp\"\nbind = \"127.0.0.1:{}\"", ports.1), "msp"),
        FcProtocol::Mavlink => ("source = \"mavlink\"".to_owned(), "mavlink"),
    };
    format!(
        "[platform]\nmass_kg = {}\nthrust_max_total_n = {}\nrate_max_rad_s = [{rx}, {ry}, {rz}]\ngravity_mps2 = {}\n\n\
         [model]\nstate_inputs = \"{state_inputs}\"\n\n\
         [control]\nrate_hz = {}\ncommand_world_mps = [{}, 0.0, 0.0]\nclock = \"lockstep\"\n\n\
         [events]\nsource = \"udp\"\nbind = \"127.0.0.1:{}\"\nsensor_width = {}\nsensor_height = {}\ndownsample = {}\nbins = {}\n\n\
         [state]\n{state}\n\n\
         [fc]\nprotocol = \"{protocol}\"\ntransport = \"serial\"\nport = \"{pty}\"\nlink_timeout_ms = 200\n\
         rates_center_deg_s = {:?}\nrates_max_deg_s = {:?}\nrates_expo = {:?}\n\
         throttle_min_us = {}\nthrottle_max_us = {}\nthrottle_quadratic = {}\n\n\
         [failsafe]\nrecover_ms = 100\n",
        q.mass_kg,
        4.0 * q.thrust_max_n(),
        q.gravity_mps2,
        (1.0 / q.control_dt_s).round(),
        model.cfg.task.eval_speed_mps,
        ports.0,
        cam.width_px,
        cam.height_px,
        cam.downsample,
        cam.bins,
        r.center_deg_s,
        r.max_deg_s,
        r.expo,
        fc.throttle.min_us,
        fc.throttle.max_us,
        fc.throttle.quadratic,
    )
}

/// The events of a stack as wire records: `counts[cell]` events at the cell's first sensor pixel, at
/// the centre of its temporal bin in the window starting at `t0_us`, one record per cell. Stacking
/// them again gives `counts`.
pub fn records_of_stack(spec: &EventStackSpec, counts: &[u16], t0_us: u64, out: &mut Vec<EventRecord>) {
    let (w, c, bins) = (spec.width(), spec.channels(), usize::from(spec.bins));
    let bin_us = u64::from(spec.window_us) / bins as u64;
    for (i, &n) in counts.iter().enumerate().filter(|(_, n)| **n > 0) {
        let (sy, sx, ch) = (i / (w * c), (i / c) % w, i % c);
        let (positive, bin) = (ch < bins, ch % bins);
        let e = Event {
            x: (sx * usize::from(spec.downsample)) as u16,
            y: (sy * usize::from(spec.downsample)) as u16,
            t_us: t0_us + bin as u64 * bin_us + bin_us / 2,
            positive,
        };
        out.push(EventRecord::Event(e, n));
    }
}

fn state_datagram(t_us: u64, quad: &QuadState<f64>) -> [u8; evpilot_core::wire::STATE_DATAGRAM_LEN] {
    let (p, v, q, w) = (quad.pos_world_m, quad.vel_world_mps, quad.att_world_body, quad.omega_body_rad_s);
    StateDatagram {
        t_us,
        pos_world_m: [p.x, p.y, p.z].map(|x| x as f32),
        q_world_body: [q.w, q.x, q.y, q.z].map(|x| x as f32),
        vel_world_mps: [v.x, v.y, v.z].map(|x| x as f32),
        omega_body_rad_s: [w.x, w.y, w.z].map(|x| x as f32),
    }
    .encode()
}

/// The ports [`free_udp_port`] hands out: below the ephemeral ranges of Linux (from 32768), the BSDs
/// and Windows (from 49152), from which the kernel draws a socket bound to port 0.
pub const HANDED_OUT_PORTS: std::ops::Range<u16> = 20_000..32_000;

/// A UDP port on 127.0.0.1, free when probed, for a socket another process binds later. Drawn from
/// [`HANDED_OUT_PORTS`], so no socket bound to port 0 meanwhile (the harness's own, a parallel
/// flight's) can take it, and never the same twice in one process; processes start apart (by pid).
pub fn free_udp_port() -> Result<u16, HilError> {
    static NEXT: AtomicU32 = AtomicU32::new(0);
    let span = u32::from(HANDED_OUT_PORTS.end - HANDED_OUT_PORTS.start);
    // Fibonacci hashing spreads neighbouring pids over the range.
    let offset = std::process::id().wrapping_mul(2_654_435_761) % span;
    for _ in 0..span {
        let k = (offset + NEXT.fetch_add(1, Ordering::Relaxed)) % span;
        let port = HANDED_OUT_PORTS.start + k as u16;
        if UdpSocket::bind(("127.0.0.1", port)).is_ok() {
            return Ok(port);
        }
    }
    Err(HilError::Process(format!("no free UDP port in {HANDED_OUT_PORTS:?}")))
}

/// The companion process; killed when dropped.
struct Companion(Child);

impl Drop for Companion {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// The flight controller's end of the PTY: Betaflight over MSP, or PX4 over MAVLink.
enum FcSide {
    /// Acknowledges every `SET_RAW_RC`.
    Msp { fc: Box<SimulatedFc>, ack: [u8; 16], ack_len: usize },
    /// Streams its state (`ATTITUDE`, `LOCAL_POSITION_NED`) every step and a 1 Hz heartbeat.
    Mavlink { fc: Box<SimulatedMavFc>, endpoint: MavEndpoint, frame: Box<[u8; MAX_FRAME_LEN]>, next_heartbeat_ms: u32 },
}

struct FcPort {
    port: TTYPort,
    side: FcSide,
    buf: [u8; 1024],
}

impl FcPort {
    /// Reads what the companion wrote and feeds the FC at `now_ms` (acknowledging MSP frames);
    /// returns how many commands arrived.
    fn pump(&mut self, now_ms: u32) -> Result<u32, HilError> {
        // Timeouts; and EIO ("broken pipe") while the companion has not opened its end yet, or after it
        // exited — the FC's own signal-loss failsafe handles silence.
        let n = self.port.read(&mut self.buf).unwrap_or(0);
        match &mut self.side {
            FcSide::Msp { fc, ack, ack_len } => {
                let before = fc.rx_stats().frames;
                fc.receive(&self.buf[..n], now_ms);
                let frames = fc.rx_stats().frames - before;
                for _ in 0..frames {
                    self.port.write_all(&ack[..*ack_len]).map_err(io("acknowledging MSP"))?;
                }
                Ok(frames)
            }
            FcSide::Mavlink { fc, .. } => {
                let before = fc.commands_received();
                fc.receive(&self.buf[..n], now_ms);
                Ok(fc.commands_received() - before)
            }
        }
    }

    /// The FC's output at `now_ms`; `modes` gets its mode.
    fn update(&mut self, now_ms: u32, quad: &QuadState<f64>, modes: &mut FcModes) -> Ctbr<f64> {
        match &mut self.side {
            FcSide::Msp { fc, .. } => {
                let out = fc.update(now_ms, quad);
                modes.msp.push(fc.mode());
                out
            }
            FcSide::Mavlink { fc, .. } => {
                let out = fc.update(now_ms, quad);
                modes.mavlink.push(fc.mode());
                out
            }
        }
    }

    /// The FC's rate loop, which flies the period after [`FcPort::update`].
    fn inner_loop(&mut self) -> &mut dyn InnerLoop {
        match &mut self.side {
            FcSide::Msp { fc, .. } => fc.as_mut(),
            FcSide::Mavlink { fc, .. } => fc.as_mut(),
        }
    }

    /// MAVLink: the vehicle's state as the FC streams it (and its heartbeat once a second), at `now_ms`.
    fn send_state(&mut self, now_ms: u32, quad: &QuadState<f64>) -> Result<(), HilError> {
        let FcSide::Mavlink { endpoint, frame, next_heartbeat_ms, .. } = &mut self.side else { return Ok(()) };
        let mut messages = vec![attitude_ned(now_ms, quad), local_position_ned(now_ms, quad)];
        if now_ms >= *next_heartbeat_ms {
            *next_heartbeat_ms = now_ms + 1000;
            messages.push(px4_heartbeat());
        }
        for m in &messages {
            let n = endpoint.write(m, frame.as_mut_slice()).map_err(|e| HilError::Process(format!("MAVLink: {e}")))?;
            // The companion may not have opened its end yet: then this state is lost, as on a cold wire.
            let _ = self.port.write_all(&frame[..n]);
        }
        Ok(())
    }

    /// Frames decoded and dropped.
    fn rx(&self) -> (u32, u32) {
        match &self.side {
            FcSide::Msp { fc, .. } => (fc.rx_stats().frames, fc.rx_stats().bad_checksums),
            FcSide::Mavlink { fc, .. } => (fc.rx_stats().frames, fc.rx_stats().dropped),
        }
    }
}

/// Flight-controller modes after each step, of the protocol flown.
#[derive(Clone, Debug, Default)]
pub struct FcModes {
    /// The MSP (Betaflight-style) FC's.
    pub msp: Vec<FcMode>,
    /// The MAVLink (PX4-style) FC's.
    pub mavlink: Vec<MavFcMode>,
}

/// `F = diag(1, −1, −1)`: world ↔ NED, FLU ↔ FRD.
fn flip(v: Vec3<f64>) -> [f32; 3] {
    [v.x as f32, -v.y as f32, -v.z as f32]
}

/// `ATTITUDE` of `quad` (NED roll, pitch, yaw of the FRD body; FRD rates).
fn attitude_ned(now_ms: u32, quad: &QuadState<f64>) -> MavMessage {
    let r = quad.att_world_body.to_rotation_matrix();
    // F R F: entries (i, j) change sign when exactly one of i, j is 0.
    let s = |i: usize, j: usize| if (i == 0) != (j == 0) { -r[i][j] } else { r[i][j] };
    let [wx, wy, wz] = flip(quad.omega_body_rad_s);
    MavMessage::ATTITUDE(ATTITUDE_DATA {
        time_boot_ms: now_ms,
        roll: s(2, 1).atan2(s(2, 2)) as f32,
        pitch: (-s(2, 0)).clamp(-1.0, 1.0).asin() as f32,
        yaw: s(1, 0).atan2(s(0, 0)) as f32,
        rollspeed: wx,
        pitchspeed: wy,
        yawspeed: wz,
    })
}

/// `LOCAL_POSITION_NED` of `quad`.
fn local_position_ned(now_ms: u32, quad: &QuadState<f64>) -> MavMessage {
    let ([x, y, z], [vx, vy, vz]) = (flip(quad.pos_world_m), flip(quad.vel_world_mps));
    MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA { time_boot_ms: now_ms, x, y, z, vx, vy, vz })
}

fn px4_heartbeat() -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_QUADROTOR,
        autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
        base_mode: MavModeFlag::empty(),
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

/// Flies `scenario` with the companion of `setup` in the loop (see the module docs); the camera is
/// seeded with `camera_seed`.
pub fn fly_process(
    model: &EnvModel,
    scenario: Scenario,
    camera_seed: u64,
    setup: &ProcessSetup,
) -> Result<ProcessRun, HilError> {
    std::fs::create_dir_all(&setup.work_dir).map_err(io("creating the work directory"))?;
    let (fc_cfg, _) = setup.fc.msp(model);
    let (master, slave) = TTYPort::pair().map_err(|e| HilError::Process(format!("opening a PTY pair: {e}")))?;
    let pty = slave.name().ok_or_else(|| HilError::Process("the PTY has no name".into()))?;
    drop(slave);
    let ports = (free_udp_port()?, free_udp_port()?);
    let cfg_path = setup.work_dir.join("companion.toml");
    std::fs::write(&cfg_path, companion_config(model, &fc_cfg, setup.protocol, &setup.state_inputs, ports, &pty))
        .map_err(io("writing companion.toml"))?;
    let log = setup.work_dir.join("flight.evlog");
    let stdout = std::fs::File::create(setup.work_dir.join("companion.out")).map_err(io("companion.out"))?;
    let stderr = std::fs::File::create(setup.work_dir.join("companion.err")).map_err(io("companion.err"))?;
    let child = Command::new(&setup.companion)
        .arg("--config")
        .arg(&cfg_path)
        .arg("--blob")
        .arg(&setup.blob)
        .arg("--log")
        .arg(&log)
        .stdout(Stdio::from(stdout))
        .stderr(Stdio::from(stderr))
        .spawn()
        .map_err(|e| HilError::Process(format!("starting {}: {e}", setup.companion.display())))?;
    let mut companion = Companion(child);

    let mut port = master;
    port.set_timeout(Duration::from_millis(1)).map_err(|e| HilError::Process(format!("PTY timeout: {e}")))?;
    let side = match setup.protocol {
        FcProtocol::Msp => {
            let mut ack = [0u8; 16];
            let ack_frame = Frame {
                version: Version::V1,
                direction: Direction::Response,
                flags: 0,
                command: MSP_SET_RAW_RC,
                payload: &[],
            };
            let ack_len = ack_frame.encode(&mut ack).map_err(|e| HilError::Process(format!("MSP ack: {e:?}")))?;
            FcSide::Msp { fc: Box::new(SimulatedFc::new(fc_cfg)), ack, ack_len }
        }
        FcProtocol::Mavlink => FcSide::Mavlink {
            fc: Box::new(SimulatedMavFc::new(setup.fc.mavlink(model))),
            endpoint: MavEndpoint::new(1, 1, 1, 191),
            frame: Box::new([0; MAX_FRAME_LEN]),
            next_heartbeat_ms: 0,
        },
    };
    let mut fc = FcPort { port, side, buf: [0; 1024] };
    let tx = UdpSocket::bind("127.0.0.1:0").map_err(io("binding the harness socket"))?;
    let (events_to, state_to) = (format!("127.0.0.1:{}", ports.0), format!("127.0.0.1:{}", ports.1));

    let mut env = Env::new(model.clone(), scenario);
    let forest = &env.state().scenario.forest;
    let mut cam = EventCamera::new(&model.cfg.camera, model.quad.control_dt_s, forest, env.quad(), camera_seed)?;
    let spec = cam.spec();
    let scaling: ActionScaling = model.quad.scaling;
    let period_us = u64::from(spec.window_us);
    let mut counts = vec![0u16; spec.len()];
    let (mut events, mut bytes, mut substeps) = (Vec::new(), Vec::new(), Vec::new());
    let (mut samples, mut modes, mut round_trip_s) = (Vec::new(), FcModes::default(), Vec::new());
    let (mut late_steps, mut hold_steps, mut released) = (0, 0, false);
    let mut events_on_time = Vec::new();
    let faults = setup.faults;
    let mut rng = ChaCha8Rng::seed_from_u64(faults.seed);
    // Event datagrams waiting, each with the tick before which it leaves.
    let mut late: Vec<(u64, Vec<u8>)> = Vec::new();
    // Time flown, ms, for the faults' schedule.
    let flown_ms = |samples: &Vec<Sample>| (samples.len() as u64 * period_us / 1000) as u32;
    let after = |at: Option<u32>, now: u32| at.is_some_and(|t| now >= t);
    let start = Instant::now();
    let mut t_us = 0u64;
    loop {
        // The window [t_us, t_us + period) is flown (or, held, passes), then closed by a tick.
        let now_ms = (t_us / 1000) as u32;
        events.clear();
        if released {
            let out = fc.update(now_ms, env.quad(), &mut modes);
            let a = applied_action(&scaling, &out)?;
            let before = *env.quad();
            substeps.clear();
            let step = fly_period(&mut env, model, a, fc.inner_loop(), Some(&mut substeps))?;
            samples.push(Sample::of(env.time_s(), env.quad(), a, step.reward));
            if step.done.is_some() {
                break;
            }
            cam.step(&before, &substeps, &mut counts)?;
            records_of_stack(&spec, &counts, t_us, &mut events);
        }
        // Held, the first tick is repeated until the companion answers it (it ignores repeats).
        if released || t_us == 0 {
            t_us += period_us;
        }
        let sent = Instant::now();
        let flown = flown_ms(&samples);
        if !after(faults.stop_state_at_ms, flown) {
            match setup.protocol {
                FcProtocol::Msp => {
                    tx.send_to(&state_datagram(t_us, env.quad()), &state_to).map_err(io("sending state"))?;
                }
                FcProtocol::Mavlink if !after(faults.cut_link_at_ms, flown) => {
                    fc.send_state((t_us / 1000) as u32, env.quad())?
                }
                FcProtocol::Mavlink => {}
            }
        }
        // Delayed datagrams of earlier periods due at this tick leave first (none without the fault).
        if late.iter().any(|(at, _)| *at <= t_us) {
            let (due, waiting): (Vec<_>, Vec<_>) = late.drain(..).partition(|(at, _)| *at <= t_us);
            late = waiting;
            for (_, datagram) in due {
                tx.send_to(&datagram, &events_to).map_err(io("sending events"))?;
            }
        }
        let mut on_time = false;
        if !after(faults.freeze_camera_at_ms, flown) {
            // This period's datagrams leave now or, delayed, `periods` ticks later.
            let release_us = match faults.delay_events {
                Some(d) if released && flown >= d.from_ms && rng.random_bool(d.prob.clamp(0.0, 1.0)) => {
                    Some(t_us + u64::from(d.periods.max(1)) * period_us)
                }
                _ => None,
            };
            // The camera's datagrams (an empty one when nothing moved), each maybe lost.
            for chunk in events.chunks(RECORDS_PER_DATAGRAM).chain(events.is_empty().then_some(&[][..])) {
                bytes.clear();
                chunk.iter().for_each(|r| bytes.extend_from_slice(&encode_event_record(r)));
                if released && faults.drop_events_prob > 0.0 && rng.random_bool(faults.drop_events_prob) {
                    continue;
                }
                match release_us {
                    Some(at) => late.push((at, bytes.clone())),
                    None => {
                        tx.send_to(&bytes, &events_to).map_err(io("sending events"))?;
                        on_time = true;
                    }
                }
            }
        }
        if released {
            events_on_time.push(on_time);
        }
        tx.send_to(&encode_event_record(&EventRecord::Tick(t_us)), &events_to).map_err(io("sending the tick"))?;
        // The companion's answer to this tick.
        let now_ms = (t_us / 1000) as u32;
        let timeout = match (released, setup.real_time) {
            (false, _) => Duration::from_millis(50),
            (true, true) => ANSWER_TIMEOUT,
            (true, false) => LOCKSTEP_TIMEOUT,
        };
        let mut answered = false;
        let cut = after(faults.cut_link_at_ms, flown);
        while sent.elapsed() < timeout {
            if cut {
                // Nothing gets through; the companion's writes pile up unread.
                std::thread::sleep(Duration::from_micros(200));
                answered = true;
                break;
            }
            if fc.pump(now_ms)? > 0 {
                answered = true;
                break;
            }
        }
        if !released {
            released = answered;
            hold_steps += 1;
            if start.elapsed() > STARTUP_TIMEOUT {
                return Err(HilError::Process(format!(
                    "the companion sent nothing in {STARTUP_TIMEOUT:?}; see {}",
                    setup.work_dir.join("companion.err").display()
                )));
            }
            if let Ok(Some(status)) = companion.0.try_wait() {
                return Err(HilError::Process(format!(
                    "the companion exited ({status}); see {}",
                    setup.work_dir.join("companion.err").display()
                )));
            }
            continue;
        }
        if !answered && !setup.real_time {
            return Err(HilError::Process(format!(
                "the companion did not answer the tick at {t_us} µs in {LOCKSTEP_TIMEOUT:?}; see {}",
                setup.work_dir.join("companion.err").display()
            )));
        }
        let rt = sent.elapsed();
        round_trip_s.push(rt.as_secs_f64());
        if rt.as_micros() as u64 > period_us {
            late_steps += 1;
        }
        if setup.real_time {
            let due = start + Duration::from_micros(t_us);
            if let Some(wait) = due.checked_duration_since(Instant::now()) {
                std::thread::sleep(wait);
            }
        }
    }
    let (frames_ok, frames_bad) = fc.rx();
    let stats = env.state().stats;
    // End the stream: the companion finishes its last record, prints its summary and exits.
    tx.send_to(&encode_event_record(&EventRecord::End), &events_to).map_err(io("ending the stream"))?;
    let wait = Instant::now();
    while companion.0.try_wait().map_err(io("waiting for the companion"))?.is_none() && wait.elapsed() < EXIT_TIMEOUT {
        std::thread::sleep(Duration::from_millis(2));
    }
    drop(companion);
    let companion_output = std::fs::read_to_string(setup.work_dir.join("companion.out")).unwrap_or_default();
    // The companion writes its own log (`ProcessRun::log`).
    let run = ClosedLoopRun {
        samples,
        stats,
        fc_modes: modes.msp,
        frames_ok,
        frames_bad,
        policy_step_s: round_trip_s,
        log: Vec::new(),
    };
    Ok(ProcessRun { run, mav_modes: modes.mavlink, late_steps, hold_steps, events_on_time, log, companion_output })
}

/// The companion binary beside the running executable (`target/<profile>/`), if it was built.
pub fn companion_beside_exe() -> Option<PathBuf> {
    let exe = std::env::current_exe().ok()?;
    let dir: &Path = exe.parent()?;
    // Test binaries live one level down, in `deps/`.
    [dir.join("evpilot-companion"), dir.parent()?.join("evpilot-companion")].into_iter().find(|p| p.is_file())
}

#[cfg(test)]
mod tests {
    use super::*;
    use evpilot_core::event_stack::EventStack;

    #[test]
    fn handed_out_ports_are_free_distinct_and_outside_the_kernels_ephemeral_range() {
        let ports: Vec<u16> = (0..64).map(|_| free_udp_port().unwrap()).collect();
        let mut distinct = ports.clone();
        distinct.sort_unstable();
        distinct.dedup();
        assert_eq!(distinct.len(), ports.len(), "{ports:?}");
        assert!(ports.iter().all(|p| HANDED_OUT_PORTS.contains(p)));
        // Each is bindable at once (no other socket holds it).
        let sockets: Vec<_> = ports.iter().map(|&p| UdpSocket::bind(("127.0.0.1", p)).unwrap()).collect();
        // And port 0 draws from the kernel's own range, which the handed-out ports stay below.
        let drawn = UdpSocket::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
        assert!(drawn >= HANDED_OUT_PORTS.end, "kernel drew {drawn}");
        if let Ok(range) = std::fs::read_to_string("/proc/sys/net/ipv4/ip_local_port_range") {
            let low: u16 = range.split_whitespace().next().unwrap().parse().unwrap();
            assert!(HANDED_OUT_PORTS.end <= low, "ephemeral ports from {low}");
        }
        drop(sockets);
    }

    #[test]
    fn stacks_survive_the_trip_through_events() {
        let spec = EventStackSpec { sensor_width: 48, sensor_height: 36, downsample: 3, bins: 2, window_us: 20_000 };
        let counts: Vec<u16> = (0..spec.len()).map(|i| ((i * 7919) % 5) as u16).collect();
        let mut records = Vec::new();
        records_of_stack(&spec, &counts, 40_000, &mut records);
        assert_eq!(records.len(), counts.iter().filter(|&&c| c > 0).count(), "one record per cell");
        let mut again = vec![0u16; spec.len()];
        let mut stack = EventStack::new(spec, 40_000, &mut again).unwrap();
        for r in &records {
            let EventRecord::Event(e, n) = *r else { panic!("{r:?}") };
            (0..n).for_each(|_| stack.push(e.x, e.y, e.t_us, e.positive));
        }
        assert_eq!(stack.stats().accepted, counts.iter().map(|&c| u32::from(c)).sum::<u32>());
        assert_eq!(again, counts);
    }
}
