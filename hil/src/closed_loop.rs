//! The in-process closed loop: simulator → policy → CTBR → Betaflight RC channels → `MSP_SET_RAW_RC`
//! bytes → faulty link → simulated flight controller → its rate PID and mixer → the simulator's
//! motors, one control period at a time; or over MAVLink ([`fly_mavlink`]: `SET_ATTITUDE_TARGET` to the PX4-style FC of
//! [`crate::mav_fc`]). The policy is a state policy ([`fly_msp`], e.g. the scripted controller) or an event policy
//! ([`fly_msp_events`]: the event camera renders every step just flown, as on the aircraft, and the
//! policy sees that step's event stack — the fixed-point blob of [`crate::blob_pilot`], or a float
//! student).

use std::time::Instant;

use evpilot_core::failsafe::FailsafeState;
use evpilot_core::flight_log::{FLAG_LINK_UP, FLAG_SENT, FLAG_STATE_VALID, LogRecord, SetpointKind};
use evpilot_core::mav::{MAX_FRAME_LEN, MavEndpoint, MavStats};
use evpilot_core::msp::{self, Version};
use evpilot_core::rc::{RC_CHANNELS, RcMapper};
use evpilot_core::{ActionScaling, CtbrCommand};
use evpilot_sim::dynamics::{Ctbr, QuadState};
use evpilot_sim::env::StepOutcome;
use evpilot_sim::events::camera_rig::EventCamera;
use evpilot_sim::trajectory::Sample;
use evpilot_sim::{Env, EnvModel, EpisodeStats, Policy, Scenario, SimError};

use crate::HilError;
use crate::fc::{FcMode, SimulatedFc};
use crate::fc_config::FcSettings;
use crate::link::{Link, LinkFaults};
use crate::mav_fc::{MavFcMode, SimulatedMavFc};
use crate::rate_pid::InnerLoop;

/// Result of a closed-loop episode.
#[derive(Clone, Debug)]
pub struct ClosedLoopRun {
    /// One sample per control step.
    pub samples: Vec<Sample>,
    /// Episode statistics.
    pub stats: EpisodeStats,
    /// Flight-controller mode after each step.
    pub fc_modes: Vec<FcMode>,
    /// Frames the flight controller decoded.
    pub frames_ok: u32,
    /// Frames dropped by the flight controller's decoder.
    pub frames_bad: u32,
    /// Wall time of each policy step, s (the event policy's inference; empty for state policies).
    pub policy_step_s: Vec<f64>,
    /// In-process event policies ([`fly_msp_events`]): one record per control period in the
    /// companion's flight-log format (the policy always flies, since no companion failsafe runs
    /// in-process, and its inputs are fresh every period); empty otherwise.
    pub log: Vec<LogRecord>,
}

/// The normalised action a flight controller's CTBR output amounts to.
pub(crate) fn applied_action(scaling: &ActionScaling, out: &Ctbr<f64>) -> Result<[f32; 4], SimError> {
    let applied = CtbrCommand {
        thrust_mps2: out.thrust_mps2 as f32,
        rate_rad_s: [out.rate_body_rad_s.x as f32, out.rate_body_rad_s.y as f32, out.rate_body_rad_s.z as f32],
    };
    scaling.action(&applied).map_err(|source| SimError::NonFiniteAction { env: 0, source })
}

/// One control period of `env` flown by the flight controller's inner loop `fc` (its rotor speeds
/// every substep): `applied` is the normalised action the FC's setpoint amounts to, and the loop flies
/// that action's command (the setpoint at the action's single precision).
/// With `substeps`, the state after each substep is appended.
pub(crate) fn fly_period(
    env: &mut Env,
    model: &EnvModel,
    applied: [f32; 4],
    fc: &mut dyn InnerLoop,
    substeps: Option<&mut Vec<QuadState<f64>>>,
) -> Result<StepOutcome, SimError> {
    let cmd = model.command(applied, 0)?;
    let mut starts = substeps;
    let recorded = starts.as_ref().map_or(0, |v| v.len());
    let step = env.step_rotors(applied, |quad| {
        if let Some(v) = starts.as_mut() {
            v.push(*quad);
        }
        Ok::<_, SimError>(fc.rotors_rad_s(&model.quad, &cmd, quad))
    })?;
    // Each substep's start was recorded; the camera wants each one's end.
    if let Some(v) = starts {
        v.remove(recorded);
        v.push(*env.quad());
    }
    Ok(step)
}

/// The companion-to-FC side of one flight: action → CTBR → RC µs → MSP frame → link → simulated FC.
struct MspChain {
    fc: SimulatedFc,
    link: Link,
    mapper: RcMapper,
    frame: [u8; 64],
    arrived: Vec<u8>,
    dt_ms: u32,
    fc_modes: Vec<FcMode>,
    /// The channels of the last frame sent.
    rc_us: [u16; RC_CHANNELS],
}

impl MspChain {
    fn new(model: &EnvModel, fc: &FcSettings, faults: LinkFaults, seed: u64) -> Self {
        let (fc_cfg, mapper) = fc.msp(model);
        Self {
            fc: SimulatedFc::new(fc_cfg),
            link: Link::new(faults, seed),
            mapper,
            frame: [0u8; 64],
            arrived: Vec::new(),
            dt_ms: (model.quad.control_dt_s * 1000.0).round() as u32,
            fc_modes: Vec::new(),
            rc_us: [0; RC_CHANNELS],
        }
    }

    fn finish(
        self,
        samples: Vec<Sample>,
        stats: EpisodeStats,
        policy_step_s: Vec<f64>,
        log: Vec<LogRecord>,
    ) -> ClosedLoopRun {
        let rx = self.fc.rx_stats();
        ClosedLoopRun {
            samples,
            stats,
            fc_modes: self.fc_modes,
            frames_ok: rx.frames,
            frames_bad: rx.bad_checksums,
            policy_step_s,
            log,
        }
    }
}

/// The companion-to-FC side of a flight in one protocol: action in, the action the FC's output
/// amounts to out.
trait Chain {
    /// Sends `action` at control step `k`; returns the normalised action the FC applies.
    fn apply(
        &mut self,
        model: &EnvModel,
        k: u32,
        action: [f32; 4],
        quad: &QuadState<f64>,
    ) -> Result<[f32; 4], SimError>;

    /// The flight controller's inner loop, which flies the period after [`Chain::apply`].
    fn inner_loop(&mut self) -> &mut dyn InnerLoop;
}

impl Chain for MspChain {
    fn apply(
        &mut self,
        model: &EnvModel,
        k: u32,
        action: [f32; 4],
        quad: &QuadState<f64>,
    ) -> Result<[f32; 4], SimError> {
        let now_ms = k * self.dt_ms;
        let scaling = &model.quad.scaling;
        let cmd = scaling.command(action).map_err(|source| SimError::NonFiniteAction { env: 0, source })?;
        self.rc_us = self.mapper.of_command(&cmd);
        let n = msp::encode_set_raw_rc(Version::V1, &self.rc_us, &mut self.frame).unwrap_or(0);
        self.arrived.clear();
        self.link.transmit(&self.frame[..n], now_ms, &mut self.arrived);
        self.fc.receive(&self.arrived, now_ms);
        let out = self.fc.update(now_ms, quad);
        self.fc_modes.push(self.fc.mode());
        applied_action(scaling, &out)
    }

    fn inner_loop(&mut self) -> &mut dyn InnerLoop {
        &mut self.fc
    }
}

/// Flies `scenario` with the state policy `policy` through `chain`.
fn fly_chain(
    chain: &mut dyn Chain,
    model: &EnvModel,
    scenario: Scenario,
    policy: &mut dyn Policy,
) -> Result<(Vec<Sample>, EpisodeStats), SimError> {
    let mut env = Env::new(model.clone(), scenario);
    policy.reset();
    let mut samples = Vec::new();
    for k in 0u32.. {
        let action = policy.act(&env);
        let a = chain.apply(model, k, action, env.quad())?;
        let step = fly_period(&mut env, model, a, chain.inner_loop(), None)?;
        samples.push(Sample::of(env.time_s(), env.quad(), a, step.reward));
        if step.done.is_some() {
            break;
        }
    }
    Ok((samples, env.state().stats))
}

/// Flies `scenario` with `policy` through MSP, the link and the simulated FC set by `fc`.
pub fn fly_msp(
    model: &EnvModel,
    fc: &FcSettings,
    scenario: Scenario,
    faults: LinkFaults,
    seed: u64,
    policy: &mut dyn Policy,
) -> Result<ClosedLoopRun, SimError> {
    let mut chain = MspChain::new(model, fc, faults, seed);
    let (samples, stats) = fly_chain(&mut chain, model, scenario, policy)?;
    Ok(chain.finish(samples, stats, Vec::new(), Vec::new()))
}

/// Result of a flight through MAVLink.
#[derive(Clone, Debug)]
pub struct MavRun {
    /// One sample per control step.
    pub samples: Vec<Sample>,
    /// Episode statistics.
    pub stats: EpisodeStats,
    /// Flight-controller mode after each step.
    pub modes: Vec<MavFcMode>,
    /// Frames the flight controller decoded, and dropped.
    pub rx: MavStats,
}

/// The companion-to-FC side over MAVLink: action → CTBR → `SET_ATTITUDE_TARGET` (+ a 1 Hz
/// heartbeat) → link → simulated MAVLink FC.
struct MavChain {
    fc: SimulatedMavFc,
    link: Link,
    endpoint: MavEndpoint,
    frame: [u8; MAX_FRAME_LEN],
    arrived: Vec<u8>,
    dt_ms: u32,
    modes: Vec<MavFcMode>,
}

impl Chain for MavChain {
    fn apply(
        &mut self,
        model: &EnvModel,
        k: u32,
        action: [f32; 4],
        quad: &QuadState<f64>,
    ) -> Result<[f32; 4], SimError> {
        let now_ms = k * self.dt_ms;
        let scaling = &model.quad.scaling;
        let cmd = scaling.command(action).map_err(|source| SimError::NonFiniteAction { env: 0, source })?;
        self.arrived.clear();
        if now_ms % 1000 < self.dt_ms {
            let n = self.endpoint.heartbeat(&mut self.frame).unwrap_or(0);
            self.link.transmit(&self.frame[..n], now_ms, &mut self.arrived);
        }
        let n = self.endpoint.set_attitude_target(now_ms, &cmd, scaling, &mut self.frame).unwrap_or(0);
        self.link.transmit(&self.frame[..n], now_ms, &mut self.arrived);
        self.fc.receive(&self.arrived, now_ms);
        let out = self.fc.update(now_ms, quad);
        self.modes.push(self.fc.mode());
        applied_action(scaling, &out)
    }

    fn inner_loop(&mut self) -> &mut dyn InnerLoop {
        &mut self.fc
    }
}

/// Flies `scenario` with `policy` through MAVLink, the link and the simulated MAVLink FC set by `fc`.
pub fn fly_mavlink(
    model: &EnvModel,
    fc: &FcSettings,
    scenario: Scenario,
    faults: LinkFaults,
    seed: u64,
    policy: &mut dyn Policy,
) -> Result<MavRun, SimError> {
    let mut chain = MavChain {
        fc: SimulatedMavFc::new(fc.mavlink(model)),
        link: Link::new(faults, seed),
        endpoint: MavEndpoint::new(1, 191, 1, 1),
        frame: [0u8; MAX_FRAME_LEN],
        arrived: Vec::new(),
        dt_ms: (model.quad.control_dt_s * 1000.0).round() as u32,
        modes: Vec::new(),
    };
    let (samples, stats) = fly_chain(&mut chain, model, scenario, policy)?;
    Ok(MavRun { samples, stats, modes: chain.modes, rx: chain.fc.rx_stats() })
}

/// A policy that flies on events: each control step it sees the event stack of the step just flown
/// (zeros at the first) and the teacher-layout observation, from which it takes what it is deployed
/// with (command, previous action, state).
pub trait EventPolicy {
    /// Clears recurrent state; called before every flight.
    fn reset(&mut self);
    /// The normalised action for event counts `counts` (HWC) and observation `obs`.
    fn act(&mut self, counts: &[u16], obs: &[f32]) -> Result<[f32; 4], HilError>;
}

/// Flies `scenario` with the event policy `policy` through MSP, the link and the simulated FC set by
/// `fc`; the event camera (seeded by `camera_seed`) renders every step. Records the wall time of each
/// policy step.
pub fn fly_msp_events(
    model: &EnvModel,
    fc: &FcSettings,
    scenario: Scenario,
    faults: LinkFaults,
    seed: u64,
    camera_seed: u64,
    policy: &mut dyn EventPolicy,
) -> Result<ClosedLoopRun, HilError> {
    let mut chain = MspChain::new(model, fc, faults, seed);
    let mut env = Env::new(model.clone(), scenario);
    let forest = &env.state().scenario.forest;
    let mut cam = EventCamera::new(&model.cfg.camera, model.quad.control_dt_s, forest, env.quad(), camera_seed)?;
    let mut counts = vec![0u16; cam.spec().len()];
    policy.reset();
    let (mut samples, mut substeps, mut policy_step_s, mut log) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for k in 0u32.. {
        let t0 = Instant::now();
        let action = policy.act(&counts, env.observation())?;
        let step_s = t0.elapsed().as_secs_f64();
        policy_step_s.push(step_s);
        let a = chain.apply(model, k, action, env.quad())?;
        let events = counts.iter().map(|&c| u32::from(c)).sum();
        let link_up = chain.fc.mode() == FcMode::Rc;
        log.push(period_record(model, &env, (k, chain.dt_ms), (events, link_up), action, chain.rc_us, step_s)?);
        let before = *env.quad();
        substeps.clear();
        let step = fly_period(&mut env, model, a, &mut chain.fc, Some(&mut substeps))?;
        samples.push(Sample::of(env.time_s(), env.quad(), a, step.reward));
        if step.done.is_some() {
            break;
        }
        cam.step(&before, &substeps, &mut counts)?;
    }
    Ok(chain.finish(samples, env.state().stats, policy_step_s, log))
}

/// Control period `k` (of `dt_ms`) of an in-process flight as the companion would log it: the state
/// `env` is in, the stack's `events`, whether the link is up (the FC flies on RC, so the companion
/// would hear its replies), the policy's `action` and its command, the RC channels sent, and the
/// policy step's time.
fn period_record(
    model: &EnvModel,
    env: &Env,
    (k, dt_ms): (u32, u32),
    (events, link_up): (u32, bool),
    action: [f32; 4],
    rc_us: [u16; RC_CHANNELS],
    step_s: f64,
) -> Result<LogRecord, SimError> {
    let cmd = model.quad.scaling.command(action).map_err(|source| SimError::NonFiniteAction { env: 0, source })?;
    let q = env.quad();
    let f32s = |v: [f64; 3]| v.map(|x| x as f32);
    let (p, v, a) = (q.pos_world_m, q.vel_world_mps, q.att_world_body);
    // Roll, pitch, yaw of the body (FLU) in the world frame.
    let rpy = [
        (2.0 * (a.w * a.x + a.y * a.z)).atan2(1.0 - 2.0 * (a.x * a.x + a.y * a.y)),
        (2.0 * (a.w * a.y - a.z * a.x)).clamp(-1.0, 1.0).asin(),
        (2.0 * (a.w * a.z + a.x * a.y)).atan2(1.0 - 2.0 * (a.y * a.y + a.z * a.z)),
    ];
    let policy_us = (step_s * 1e6) as u32;
    Ok(LogRecord {
        // The companion's clock: period k runs on the tick that closes window k, (k + 1) periods in.
        t_ms: (k + 1) * dt_ms,
        step: k,
        events,
        events_rejected: 0,
        events_age_ms: 0,
        state_age_ms: 0,
        failsafe: FailsafeState::Nominal,
        fault: None,
        setpoint: SetpointKind::Policy,
        flags: FLAG_STATE_VALID | FLAG_SENT | if link_up { FLAG_LINK_UP } else { 0 },
        pos_world_m: f32s([p.x, p.y, p.z]),
        vel_world_mps: f32s([v.x, v.y, v.z]),
        rpy_rad: f32s(rpy),
        cmd_world_mps: f32s(env.state().scenario.command_world_mps),
        action,
        thrust_mps2: cmd.thrust_mps2,
        rate_rad_s: cmd.rate_rad_s,
        rc_us,
        policy_us,
        work_us: policy_us,
        late_us: 0,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use evpilot_sim::controller::HoverAndGo;
    use evpilot_sim::{DoneReason, SimConfig, testset};

    fn model() -> EnvModel {
        EnvModel::new(SimConfig::default()).unwrap()
    }

    #[test]
    fn msp_in_the_loop_flies_like_the_direct_controller() {
        let m = model();
        let t = testset::test_forests()[0];
        let mut direct = Env::new(m.clone(), testset::scenario(&m, &t));
        let ctl = HoverAndGo::default();
        direct.fly(&mut ctl.clone()).unwrap();
        let run =
            fly_msp(&m, &FcSettings::default(), testset::scenario(&m, &t), LinkFaults::default(), 1, &mut ctl.clone())
                .unwrap();
        assert_eq!(direct.state().stats.done, Some(DoneReason::Success));
        assert_eq!(run.stats.done, Some(DoneReason::Success), "{:?}", run.stats);
        // Microsecond quantisation of the sticks changes the flight only slightly.
        let (a, b) = (direct.state().stats.steps as f64, run.stats.steps as f64);
        assert!((a - b).abs() <= 0.05 * a, "{a} vs {b} steps");
        assert_eq!(run.frames_bad, 0);
        assert!(run.fc_modes.iter().all(|&m| m == FcMode::Rc));
    }

    #[test]
    fn a_lost_link_engages_failsafe_in_time_and_the_vehicle_stays_in_the_box() {
        let m = model();
        let t = testset::test_forests()[0];
        let cut_ms = 3000;
        let fly = |fc: &FcSettings| {
            let faults = LinkFaults { cut_at_ms: Some(cut_ms), ..LinkFaults::default() };
            fly_msp(&m, fc, testset::scenario(&m, &t), faults, 2, &mut HoverAndGo::default()).unwrap()
        };
        let dt = 20;
        let stages = |run: &ClosedLoopRun| {
            let at = |mode| run.fc_modes.iter().position(|&m| m == mode).unwrap() as u32 * dt;
            (at(FcMode::FailsafeStage1), at(FcMode::FailsafeStage2))
        };
        // The `[fc]` settings set the timing: signal loss after 300 ms, stage 1 for 1 s.
        let slow = FcSettings { rx_loss_ms: 300, failsafe_delay_ms: 1000, ..FcSettings::default() };
        let (stage1, stage2) = stages(&fly(&slow));
        assert!(stage1 > cut_ms + 300 - dt && stage1 <= cut_ms + 300 + dt, "stage 1 at {stage1} ms");
        assert!(stage2 >= stage1 + 1000 && stage2 <= stage1 + 1000 + dt, "stage 2 at {stage2} ms");
        let run = fly(&FcSettings::default());
        let (stage1, stage2) = stages(&run);
        let cut = LinkFaults { cut_at_ms: Some(cut_ms), ..LinkFaults::default() };
        let verdict =
            crate::fault_check::Expected::of_link(&cut, &FcSettings::default(), dt).judge(&run, &[], (&[], &[]), dt);
        assert!(verdict.passed, "{verdict:?}");
        // The last frame arrived just before the cut; signal loss is declared 150 ms later, within one
        // control period.
        assert!(stage1 > cut_ms + 150 - dt && stage1 <= cut_ms + 150 + dt, "stage 1 at {stage1} ms");
        assert!(stage2 >= stage1 + 1500 && stage2 <= stage1 + 1500 + dt, "stage 2 at {stage2} ms");
        // Level during stage 1: tilt back under 10° within a second.
        let k = (stage1 / dt + 50) as usize;
        let q = run.samples[k].att_wxyz;
        let tilt = (1.0 - 2.0 * (q[1] * q[1] + q[2] * q[2])).clamp(-1.0, 1.0).acos().to_degrees();
        assert!(tilt < 10.0, "tilt {tilt}° one second into stage 1");
        // Disarmed, it falls to the ground inside the box (no wall, tree or ceiling).
        assert_eq!(run.stats.done, Some(DoneReason::Ground), "{:?}", run.stats);
    }

    #[test]
    fn the_fcs_rate_pid_flies_the_vehicle() {
        let m = model();
        let t = testset::test_forests()[0];
        let fly = |fc: &FcSettings| {
            fly_msp(&m, fc, testset::scenario(&m, &t), LinkFaults::default(), 1, &mut HoverAndGo::default()).unwrap()
        };
        let p = fly(&FcSettings::default());
        // A PID with integral and derivative terms flies the same course, not the same bits.
        let pid = FcSettings { pid_i_per_s2: [20.0; 3], pid_d: [0.02; 3], ..FcSettings::default() };
        let pid = fly(&pid);
        assert_eq!(pid.stats.done, p.stats.done);
        assert!(pid.samples != p.samples, "the gains reach the rate loop");
        let apart = pid
            .samples
            .iter()
            .zip(&p.samples)
            .map(|(a, b)| (0..3).map(|k| (a.pos_world_m[k] - b.pos_world_m[k]).abs()).fold(0.0, f64::max))
            .fold(0.0, f64::max);
        assert!(apart < 0.5, "{apart} m apart");
        // Without any gain the rate loop commands no torque: the vehicle never turns, whatever the
        // controller asks.
        let spin =
            |run: &ClosedLoopRun| run.samples.iter().flat_map(|s| s.omega_body_rad_s).map(f64::abs).fold(0.0, f64::max);
        let none = fly(&FcSettings { pid_p_per_s: Some([0.0; 3]), ..FcSettings::default() });
        assert!(spin(&p) > 0.1 && spin(&none) == 0.0, "body rates up to {} and {} rad/s", spin(&p), spin(&none));
    }

    #[test]
    fn mavlink_in_the_loop_flies_like_the_direct_controller() {
        let m = model();
        let t = testset::test_forests()[0];
        let mut direct = Env::new(m.clone(), testset::scenario(&m, &t));
        let ctl = HoverAndGo::default();
        direct.fly(&mut ctl.clone()).unwrap();
        let run = fly_mavlink(
            &m,
            &FcSettings::default(),
            testset::scenario(&m, &t),
            LinkFaults::default(),
            1,
            &mut ctl.clone(),
        )
        .unwrap();
        assert_eq!(run.stats.done, Some(DoneReason::Success), "{:?}", run.stats);
        // f32 rates and thrust on the wire: the flight is the direct one, step for step.
        assert_eq!(run.stats.steps, direct.state().stats.steps);
        assert_eq!(run.rx.dropped, 0);
        assert!(run.modes.iter().all(|&m| m == MavFcMode::Offboard));
    }

    #[test]
    fn lost_mavlink_setpoints_make_the_fc_land_inside_the_box() {
        let m = model();
        let t = testset::test_forests()[0];
        let faults = LinkFaults { cut_at_ms: Some(2000), ..LinkFaults::default() };
        let run =
            fly_mavlink(&m, &FcSettings::default(), testset::scenario(&m, &t), faults, 2, &mut HoverAndGo::default())
                .unwrap();
        let land = run.modes.iter().position(|&m| m == MavFcMode::Land).unwrap() as u32 * 20;
        // The last setpoint arrived just before the cut; PX4's 1 s offboard loss, within a period.
        assert!((2000 + 1000 - 20..=2000 + 1000 + 20).contains(&land), "land at {land} ms");
        assert!(run.modes[land as usize / 20..].iter().all(|&m| m == MavFcMode::Land), "latched");
        assert_eq!(run.stats.done, Some(DoneReason::Ground), "{:?}", run.stats);
    }

    /// The companion failsafe's MAVLink setpoints: a level attitude levels the vehicle, a disarm
    /// command cuts the motors.
    #[test]
    fn level_and_disarm_setpoints_reach_the_mavlink_fc() {
        use evpilot_core::failsafe::Setpoint;
        use evpilot_sim::math::Quat;
        let m = model();
        let mut fc = SimulatedMavFc::new(FcSettings::default().mavlink(&m));
        let mut ep = MavEndpoint::new(1, 191, 1, 1);
        let mut frame = [0u8; MAX_FRAME_LEN];
        let mut quad = m.quad.hover_state([50.0, 50.0, 3.0], 0.0);
        quad.att_world_body = Quat::new(0.95, 0.3, 0.1, 0.0).normalized();
        let n = ep.setpoint(0, &Setpoint::Level { thrust_mps2: 9.81 }, 0.0, &m.quad.scaling, &mut frame).unwrap();
        fc.receive(&frame[..n], 0);
        let out = fc.update(0, &quad);
        assert_eq!(fc.mode(), MavFcMode::Offboard);
        assert!((out.thrust_mps2 - 9.81).abs() < 1e-4, "{}", out.thrust_mps2);
        // Rolled right (+x), pitched: the level rates turn it back (negative roll rate).
        assert!(out.rate_body_rad_s.x < -0.5, "{:?}", out.rate_body_rad_s);
        let n = ep.setpoint(20, &Setpoint::Disarm, 0.0, &m.quad.scaling, &mut frame).unwrap();
        fc.receive(&frame[..n], 20);
        let out = fc.update(20, &quad);
        assert_eq!((fc.mode(), out.thrust_mps2), (MavFcMode::Disarmed, 0.0));
    }

    #[test]
    fn corrupted_and_dropped_bytes_are_harmless() {
        let m = model();
        let t = testset::test_forests()[2];
        // 0.2 % of bytes lost and 0.2 % corrupted: about 9 % of frames lost, never 8 in a row.
        let faults = LinkFaults { drop_prob: 0.002, corrupt_prob: 0.002, cut_at_ms: None };
        let run = fly_msp(&m, &FcSettings::default(), testset::scenario(&m, &t), faults, 3, &mut HoverAndGo::default())
            .unwrap();
        assert_eq!(run.stats.done, Some(DoneReason::Success), "{:?}", run.stats);
        assert!(run.frames_bad > 0, "the decoder saw corrupted frames");
        assert!(run.frames_ok < run.stats.steps, "some frames were lost");
        assert!(run.fc_modes.iter().all(|&m| m == FcMode::Rc), "isolated lost frames never trip the 150 ms failsafe");
        let verdict =
            crate::fault_check::Expected::of_link(&faults, &FcSettings::default(), 20).judge(&run, &[], (&[], &[]), 20);
        assert!(verdict.passed && verdict.engaged_after_ms.is_none(), "{verdict:?}");
    }
}
