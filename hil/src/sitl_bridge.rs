//! The physics side of Betaflight SITL ([`crate::sitl`]): our simulator plays the role Gazebo or
//! RealFlight plays for the SITL binary. Every dynamics substep it sends the state packet, waits for
//! the FC's motor packet and drives the rotors with it; every control period the policy's command
//! leaves as an RC packet (or, with the companion, as MSP over the SITL's UART). Before the flight the
//! vehicle is held at its start while the RC arms the FC (throttle low, arm switch low then high), as
//! Betaflight needs a disarmed-to-armed transition.

use std::io::ErrorKind;
use std::net::{SocketAddr, UdpSocket};
use std::time::{Duration, Instant};

use evpilot_core::rc::RcMapper;
use evpilot_sim::dynamics::QuadState;
use evpilot_sim::events::camera_rig::EventCamera;
use evpilot_sim::math::Vec3;
use evpilot_sim::trajectory::Sample;
use evpilot_sim::{Env, EnvModel, EpisodeStats, Policy, Scenario};

use crate::HilError;
use crate::closed_loop::EventPolicy;
use crate::fc_config::FcSettings;
use crate::sitl::{Conventions, MotorOrder, RcPacket, SERVO_PACKET_LEN, ServoPacket};

/// Where the SITL listens and we listen.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SitlAddrs {
    /// The FC's state port (Betaflight: 127.0.0.1:9003).
    pub fc_state: SocketAddr,
    /// The FC's RC port (127.0.0.1:9004).
    pub fc_rc: SocketAddr,
    /// Our motor port (Betaflight sends to 127.0.0.1:9002).
    pub motors: SocketAddr,
}

impl Default for SitlAddrs {
    /// Betaflight SITL's fixed loopback ports.
    fn default() -> Self {
        let at = |port| SocketAddr::from(([127, 0, 0, 1], port));
        Self {
            fc_state: at(crate::sitl::PORT_STATE),
            fc_rc: at(crate::sitl::PORT_RC),
            motors: at(crate::sitl::PORT_SERVO),
        }
    }
}

/// Settings of a bridged flight.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BridgeConfig {
    /// The SITL build's conventions.
    pub conventions: Conventions,
    /// How long to wait for a motor packet after a state packet.
    pub reply_timeout: Duration,
    /// Time the vehicle is held at its start while the FC arms, s (half disarmed, half armed).
    pub hold_s: f64,
    /// The FC's rates and throttle map, which the RC the bridge sends is mapped with (and, for
    /// [`crate::sitl_fc`], the simulated FC's settings).
    pub fc: FcSettings,
}

impl Default for BridgeConfig {
    fn default() -> Self {
        Self {
            conventions: Conventions::default(),
            reply_timeout: Duration::from_secs(1),
            hold_s: 1.0,
            fc: FcSettings::default(),
        }
    }
}

/// Sees each flown step: its start state and the states after its substeps.
type StepFlown<'a> = dyn FnMut(&QuadState<f64>, &[QuadState<f64>]) -> Result<(), HilError> + 'a;

/// The bridge's sockets and the vehicle's mapping.
pub struct SitlBridge {
    cfg: BridgeConfig,
    addrs: SitlAddrs,
    out: UdpSocket,
    motors: UdpSocket,
    order: MotorOrder,
}

/// Result of a bridged flight.
#[derive(Clone, Debug)]
pub struct SitlRun {
    /// One sample per control step.
    pub samples: Vec<Sample>,
    /// Episode statistics.
    pub stats: EpisodeStats,
    /// State packets sent (hold included).
    pub state_packets: u64,
    /// Wall time from each state packet to its motor packet, s.
    pub round_trip_s: Vec<f64>,
}

impl SitlBridge {
    /// Binds our motor port and a sending socket for `model`'s vehicle.
    pub fn bind(model: &EnvModel, addrs: SitlAddrs, cfg: BridgeConfig) -> Result<Self, HilError> {
        let err = |what: &str, e: std::io::Error| HilError::Process(format!("SITL bridge: {what}: {e}"));
        let order = MotorOrder::of(&model.quad).map_err(|e| HilError::Process(format!("SITL bridge: {e}")))?;
        let motors = UdpSocket::bind(addrs.motors).map_err(|e| err(&format!("binding {}", addrs.motors), e))?;
        motors.set_read_timeout(Some(cfg.reply_timeout)).map_err(|e| err("socket timeout", e))?;
        let out = UdpSocket::bind(SocketAddr::from(([127, 0, 0, 1], 0))).map_err(|e| err("sending socket", e))?;
        let addrs = SitlAddrs { motors: motors.local_addr().map_err(|e| err("motor port", e))?, ..addrs };
        Ok(Self { cfg, addrs, out, motors, order })
    }

    /// This bridge sending to a flight controller at other state and RC addresses (for an FC bound
    /// after the bridge, to the bridge's motor port).
    pub fn retarget(self, fc_state: SocketAddr, fc_rc: SocketAddr) -> Self {
        Self { addrs: SitlAddrs { fc_state, fc_rc, ..self.addrs }, ..self }
    }

    /// The addresses in use (the motor port resolved if it was 0).
    pub fn addrs(&self) -> SitlAddrs {
        self.addrs
    }

    /// Whether the FC must have its motor direction reversed (`set yaw_motors_reversed = ON`).
    pub fn motors_reversed(&self) -> bool {
        self.order.reversed
    }

    fn send(&self, bytes: &[u8], to: SocketAddr) -> Result<(), HilError> {
        self.out.send_to(bytes, to).map_err(|e| HilError::Process(format!("SITL bridge: sending to {to}: {e}")))?;
        Ok(())
    }

    /// Sends RC `channels` (µs, the rest at 1000) at `t_s`.
    pub fn send_rc(&self, channels: &[u16], t_s: f64) -> Result<(), HilError> {
        let mut channels_us = [1000u16; 16];
        for (c, &v) in channels_us.iter_mut().zip(channels) {
            *c = v;
        }
        self.send(&RcPacket { timestamp_s: t_s, channels_us }.to_bytes(), self.addrs.fc_rc)
    }

    /// Sends the state packet of `state` and returns the motor outputs that answer it, recording the
    /// round trip in `run`.
    fn exchange(
        &self,
        (state, accel, origin): (&QuadState<f64>, Vec3<f64>, Vec3<f64>),
        t_s: f64,
        model: &EnvModel,
        run: &mut SitlRun,
    ) -> Result<ServoPacket, HilError> {
        let sent = Instant::now();
        // Motor packets that arrived before this state packet answer older ones.
        self.motors.set_nonblocking(true).map_err(|e| HilError::Process(format!("SITL bridge: {e}")))?;
        let mut buf = [0u8; 64];
        while self.motors.recv_from(&mut buf).is_ok() {}
        self.motors.set_nonblocking(false).map_err(|e| HilError::Process(format!("SITL bridge: {e}")))?;
        let pkt = self.cfg.conventions.fdm(state, accel, model.quad.gravity_mps2, origin, t_s);
        self.send(&pkt.to_bytes(), self.addrs.fc_state)?;
        loop {
            match self.motors.recv_from(&mut buf) {
                Ok((SERVO_PACKET_LEN, _)) => {
                    if let Some(servo) = ServoPacket::from_bytes(&buf[..SERVO_PACKET_LEN]) {
                        run.round_trip_s.push(sent.elapsed().as_secs_f64());
                        run.state_packets += 1;
                        return Ok(servo);
                    }
                }
                Ok(_) => continue,
                Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {
                    return Err(HilError::Process(format!(
                        "no motor packet on {} within {} ms of a state packet to {}: is the SITL running and \
                         pointed at this address?",
                        self.addrs.motors,
                        self.cfg.reply_timeout.as_millis(),
                        self.addrs.fc_state
                    )));
                }
                Err(e) => return Err(HilError::Process(format!("SITL bridge: receiving motors: {e}"))),
            }
        }
    }

    /// Flies `scenario` with the state policy `policy` through the SITL: the vehicle held for
    /// [`BridgeConfig::hold_s`] while the FC arms, then the episode, the policy's command sent as RC
    /// each control period and the FC's motor outputs driving the rotors each substep.
    pub fn fly(&self, model: &EnvModel, scenario: Scenario, policy: &mut dyn Policy) -> Result<SitlRun, HilError> {
        policy.reset();
        let mut env = Env::new(model.clone(), scenario);
        self.fly_env(&mut env, &mut |env: &Env| Ok(policy.act(env)), &mut |_, _| Ok(()))
    }

    /// [`SitlBridge::fly`] with an event policy: the event camera (seeded by `camera_seed`) renders
    /// every step just flown, as on the aircraft. Records the wall time of each policy step.
    pub fn fly_events(
        &self,
        model: &EnvModel,
        scenario: Scenario,
        camera_seed: u64,
        policy: &mut dyn EventPolicy,
    ) -> Result<(SitlRun, Vec<f64>), HilError> {
        policy.reset();
        let mut env = Env::new(model.clone(), scenario);
        let forest = &env.state().scenario.forest;
        let mut cam = EventCamera::new(&model.cfg.camera, model.quad.control_dt_s, forest, env.quad(), camera_seed)?;
        let counts = std::cell::RefCell::new(vec![0u16; cam.spec().len()]);
        let mut policy_step_s = Vec::new();
        let run = self.fly_env(
            &mut env,
            &mut |env: &Env| {
                let t0 = Instant::now();
                let a = policy.act(&counts.borrow(), env.observation());
                policy_step_s.push(t0.elapsed().as_secs_f64());
                a
            },
            &mut |before, substeps| Ok(cam.step(before, substeps, &mut counts.borrow_mut())?),
        )?;
        Ok((run, policy_step_s))
    }

    /// The flight of [`SitlBridge::fly`] in `env`: `act` gives each step's action, `flown` sees each
    /// step's start state and the states after its substeps (not called after the last step).
    fn fly_env(
        &self,
        env: &mut Env,
        act: &mut dyn FnMut(&Env) -> Result<[f32; 4], HilError>,
        flown: &mut StepFlown<'_>,
    ) -> Result<SitlRun, HilError> {
        let model = env.model().clone();
        let (_, mapper) = self.cfg.fc.msp(&model);
        let origin = env.quad().pos_world_m;
        let h_s = model.quad.substep_s;
        let mut run =
            SitlRun { samples: Vec::new(), stats: env.state().stats, state_packets: 0, round_trip_s: Vec::new() };
        let held = *env.quad();
        let hold_substeps = (self.cfg.hold_s / h_s).round() as u64;
        for i in 0..hold_substeps {
            let t_s = i as f64 * h_s;
            if i % model.quad.n_substeps as u64 == 0 {
                self.send_rc(&arming_channels(&mapper, i >= hold_substeps / 2), t_s)?;
            }
            self.exchange((&held, Vec3::default(), origin), t_s, &model, &mut run)?;
        }
        let mut last_vel = held.vel_world_mps;
        let mut t_s = hold_substeps as f64 * h_s;
        let mut substeps = Vec::with_capacity(model.quad.n_substeps);
        loop {
            let action = act(env)?;
            let cmd = model.quad.scaling.command(action).map_err(|e| HilError::Policy(format!("{e:?}")))?;
            self.send_rc(&mapper.of_command(&cmd), t_s)?;
            let before = *env.quad();
            substeps.clear();
            let step = env.step_rotors(action, |state| {
                let accel = (state.vel_world_mps - last_vel).scale(1.0 / h_s);
                last_vel = state.vel_world_mps;
                let servo = self.exchange((state, accel, origin), t_s, &model, &mut run)?;
                t_s += h_s;
                substeps.push(*state);
                Ok::<_, HilError>(self.order.rotor_setpoints(&servo, model.quad.omega_range_rad_s()))
            })?;
            run.samples.push(Sample::of(env.time_s(), env.quad(), action, step.reward));
            if step.done.is_some() {
                break;
            }
            // `substeps` holds each substep's start; the camera wants each one's end.
            substeps.remove(0);
            substeps.push(*env.quad());
            flown(&before, &substeps)?;
        }
        run.stats = env.state().stats;
        Ok(run)
    }
}

/// Sticks centred, throttle low, acro, the arm switch as given (the disarmed-to-armed transition
/// Betaflight arms on).
fn arming_channels(mapper: &RcMapper, armed: bool) -> [u16; evpilot_core::rc::RC_CHANNELS] {
    let mut ch = mapper.of_setpoint(&evpilot_core::failsafe::Setpoint::Disarm);
    for (c, kind) in ch.iter_mut().zip(mapper.order) {
        if kind == evpilot_core::rc::Channel::Arm && armed {
            *c = mapper.switch_high_us;
        }
    }
    ch
}

#[cfg(test)]
mod tests {
    use evpilot_sim::controller::HoverAndGo;
    use evpilot_sim::{DoneReason, SimConfig, testset};

    use super::*;
    use crate::closed_loop::fly_msp;
    use crate::link::LinkFaults;
    use crate::sitl_fc::LoopbackSitl;

    #[test]
    fn the_sitl_protocol_flies_like_msp_to_the_same_simulated_fc() {
        let m = EnvModel::new(SimConfig::default()).unwrap();
        let sitl = LoopbackSitl::start(&m, BridgeConfig::default()).unwrap();
        let t = testset::test_forests()[0];
        let run = sitl.bridge().fly(&m, testset::scenario(&m, &t), &mut HoverAndGo::default()).unwrap();
        let fc_stats = sitl.finish().unwrap();
        let msp = fly_msp(
            &m,
            &FcSettings::default(),
            testset::scenario(&m, &t),
            LinkFaults::default(),
            1,
            &mut HoverAndGo::default(),
        )
        .unwrap();
        assert_eq!(run.stats.done, Some(DoneReason::Success), "{:?}", run.stats);
        assert_eq!(fc_stats.state_packets, run.state_packets);
        assert_eq!(fc_stats.malformed, 0);
        // The same FC, rate controller and mixer: only f32 motor outputs and the action's f32 round trip
        // on the MSP side differ.
        let worst = run
            .samples
            .iter()
            .zip(&msp.samples)
            .map(|(a, b)| (0..3).map(|i| (a.pos_world_m[i] - b.pos_world_m[i]).abs()).fold(0.0, f64::max))
            .fold(0.0, f64::max);
        // Measured: 3.2 mm over 479 steps.
        assert!(worst < 0.02, "largest position difference {worst} m");
        assert!((run.samples.len() as f64 - msp.samples.len() as f64).abs() <= 2.0);
    }

    /// Hovers and counts the events it sees.
    struct CountingHover {
        hover: [f32; 4],
        events: u64,
    }

    impl EventPolicy for CountingHover {
        fn reset(&mut self) {
            self.events = 0;
        }
        fn act(&mut self, counts: &[u16], _obs: &[f32]) -> Result<[f32; 4], HilError> {
            self.events += counts.iter().map(|&c| u64::from(c)).sum::<u64>();
            Ok(self.hover)
        }
    }

    #[test]
    fn an_event_policy_flies_through_the_sitl_on_the_steps_it_just_flew() {
        let mut cfg = SimConfig::default();
        cfg.task.max_steps = 40;
        (cfg.camera.width_px, cfg.camera.height_px) = (96, 72);
        let m = EnvModel::new(cfg).unwrap();
        let sitl = LoopbackSitl::start(&m, BridgeConfig::default()).unwrap();
        let t = testset::test_forests()[1];
        let mut pilot = CountingHover { hover: m.hover_action(), events: 0 };
        let (run, steps_s) = sitl.bridge().fly_events(&m, testset::scenario(&m, &t), 7, &mut pilot).unwrap();
        sitl.finish().unwrap();
        let sitl_events = pilot.events;
        let msp = crate::closed_loop::fly_msp_events(
            &m,
            &FcSettings::default(),
            testset::scenario(&m, &t),
            LinkFaults::default(),
            1,
            7,
            &mut pilot,
        )
        .unwrap();
        assert_eq!((run.samples.len(), steps_s.len()), (40, 40));
        assert!(sitl_events > 0, "the camera rendered the flown steps");
        // Hovering in place on both paths: the same camera sees nearly the same scene.
        let (a, b) = (sitl_events as f64, pilot.events as f64);
        assert!((a - b).abs() <= 0.2 * b, "{a} vs {b} events");
        let last = |s: &[Sample]| s.last().map(|x| x.pos_world_m).unwrap();
        let d = (0..3).map(|i| (last(&run.samples)[i] - last(&msp.samples)[i]).abs()).fold(0.0, f64::max);
        assert!(d < 0.01, "hover ends {d} m apart");
    }
}
