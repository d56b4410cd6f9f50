//! The control loop: every period, read what the flight controller and the state source sent, stack
//! the period's events, run the fixed-point policy, let the failsafe decide, send the setpoint as MSP
//! or MAVLink, and log the period. [`run`] paces it at the configured rate against a monotonic clock
//! and monitors the deadline.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use evpilot_core::blob::Blob;
use evpilot_core::failsafe::{Failsafe, FailsafeInputs, FailsafeState, Setpoint};
use evpilot_core::flight_log::{
    FLAG_DEADLINE_MISSED, FLAG_LINK_UP, FLAG_POLICY_ERROR, FLAG_SENT, FLAG_STATE_VALID, LOG_RC_CHANNELS, LogRecord,
    SetpointKind,
};
use evpilot_core::mav::{self, MavEndpoint};
use evpilot_core::msp::{self, Direction};
use evpilot_core::policy::{MAX_VECTOR, Policy};
use evpilot_core::rc::RcMapper;
use evpilot_core::{ActionScaling, CtbrCommand};

use crate::CompanionError;
use crate::command::UdpCommand;
use crate::config::{Clock, CompanionConfig, ProtocolConfig};
use crate::events::{EventSource, EventWindow};
use crate::flight_log::FlightLogWriter;
use crate::state::{StateTracker, UdpState};
use crate::transport::Transport;
use crate::vehicle::{VehicleState, euler_of_rotation};

/// MSP payload buffer of the reply decoder.
const MSP_RX_PAYLOAD: usize = 256;

/// Everything the loop reads from and writes to.
pub struct Io {
    /// The event source.
    pub events: Box<dyn EventSource>,
    /// The state datagram source (`[state] source = "udp"`).
    pub udp_state: Option<UdpState>,
    /// The command source (`[control] command_bind`).
    pub command: Option<UdpCommand>,
    /// The link to the flight controller (`None`: nothing to read or write, e.g. a dry run without one).
    pub link: Option<Transport>,
    /// Log commands without sending them.
    pub dry_run: bool,
    /// The flight log.
    pub log: FlightLogWriter,
}

/// The companion between two periods.
pub struct Companion<'a> {
    cfg: CompanionConfig,
    policy: Policy<'a>,
    events_q: Vec<i8>,
    window: EventWindow,
    tracker: StateTracker,
    io: Io,
    msp_rx: msp::Decoder<MSP_RX_PAYLOAD>,
    mav_rx: mav::MavDecoder,
    mav: MavEndpoint,
    mapper: RcMapper,
    scaling: ActionScaling,
    failsafe: Failsafe,
    last_fc_rx_us: u64,
    last_heartbeat_us: Option<u64>,
    prev_action: [f32; 4],
    cmd_world_mps: [f32; 3],
    step: u32,
    rx_buf: Vec<u8>,
    tx_buf: [u8; 2 * mav::MAX_FRAME_LEN],
    send_errors: u64,
    transitions: u64,
}

/// Timing and outcome of a whole run.
#[derive(Clone, Debug, Default)]
pub struct RunSummary {
    /// Periods run.
    pub steps: u64,
    /// Periods whose work overran the period, or that started a period late.
    pub deadline_misses: u64,
    /// Work per period, µs, in step order.
    pub work_us: Vec<u32>,
    /// Policy step per period, µs.
    pub policy_us: Vec<u32>,
    /// Failsafe state changes.
    pub transitions: u64,
    /// Periods whose setpoint was not the policy's.
    pub failsafe_steps: u64,
    /// Send failures.
    pub send_errors: u64,
}

/// `q`-quantile of `v` (nearest rank), 0 for an empty slice.
pub fn quantile(v: &[u32], q: f64) -> u32 {
    let mut s = v.to_vec();
    s.sort_unstable();
    s.get(((s.len() as f64 - 1.0) * q).round().max(0.0) as usize).copied().unwrap_or(0)
}

impl<'a> Companion<'a> {
    /// The companion for `cfg` flying `blob` over `arena` (`blob.arena_len` bytes) with `io`; checks
    /// that the blob's inputs match the configured event stack and state inputs.
    pub fn new(cfg: CompanionConfig, blob: Blob<'a>, arena: &'a mut [i8], io: Io) -> Result<Self, CompanionError> {
        let spec = cfg.event_spec();
        let events = blob.tensor(blob.inputs[0]).ok_or_else(|| CompanionError::Model("no event input".into()))?;
        let want = [spec.height(), spec.width(), spec.channels()];
        if events.dims[..3].iter().map(|&d| usize::from(d)).ne(want) {
            return Err(CompanionError::Model(format!(
                "the blob's event input is {:?} (H, W, C), the [events] section makes {want:?}",
                &events.dims[..3]
            )));
        }
        let scaling = cfg.scaling();
        let policy = Policy::new(blob, arena, scaling).map_err(|e| CompanionError::Model(format!("{e:?}")))?;
        let state_len = cfg.model.state_inputs.len();
        if policy.vector_len() != 7 + state_len {
            return Err(CompanionError::Model(format!(
                "the blob's vector input has {} values; model.state_inputs = {:?} makes 7 + {state_len}",
                policy.vector_len(),
                cfg.model.state_inputs
            )));
        }
        let hover = cfg.hover_thrust_mps2();
        let failsafe = Failsafe::new(cfg.failsafe(), hover, hover * cfg.failsafe.descend_fraction);
        let f = &cfg.fc;
        let mav = MavEndpoint::new(f.system_id, f.component_id, f.target_system, f.target_component);
        let mapper = cfg.rc_mapper();
        let hover_action =
            scaling.action(&CtbrCommand { thrust_mps2: hover, rate_rad_s: [0.0; 3] }).unwrap_or([0.0; 4]);
        Ok(Self {
            window: EventWindow::new(spec),
            events_q: vec![0; spec.len()],
            policy,
            tracker: StateTracker::default(),
            io,
            msp_rx: msp::Decoder::new(),
            mav_rx: mav::MavDecoder::new(),
            mav,
            mapper,
            scaling,
            failsafe,
            last_fc_rx_us: 0,
            last_heartbeat_us: None,
            prev_action: hover_action,
            cmd_world_mps: cfg.control.command_world_mps,
            step: 0,
            rx_buf: vec![0; 4096],
            tx_buf: [0; 2 * mav::MAX_FRAME_LEN],
            send_errors: 0,
            transitions: 0,
            cfg,
        })
    }

    /// The flight log's path.
    pub fn log_path(&self) -> &std::path::Path {
        self.io.log.path()
    }

    /// Reads everything the flight controller sent: MSP replies and MAVLink frames prove the link,
    /// MAVLink state messages update the state.
    fn receive_fc(&mut self, now_us: u64) -> Result<(), CompanionError> {
        let Some(link) = self.io.link.as_mut() else { return Ok(()) };
        loop {
            let n = link.receive(&mut self.rx_buf)?;
            if n == 0 {
                return Ok(());
            }
            for &b in &self.rx_buf[..n] {
                match self.cfg.fc.protocol {
                    ProtocolConfig::Msp => {
                        if let Some(Ok(frame)) = self.msp_rx.push(b)
                            && frame.direction != Direction::Request
                        {
                            self.last_fc_rx_us = now_us;
                        }
                    }
                    ProtocolConfig::Mavlink => {
                        let Some(Ok(rx)) = self.mav_rx.push(b) else { continue };
                        if rx.system_id != u32::from(self.cfg.fc.target_system) {
                            continue;
                        }
                        // Any frame of the flight controller's (its 1 Hz heartbeat, its state
                        // streams) proves the link.
                        self.last_fc_rx_us = now_us;
                        if let Some(u) = mav::StateUpdate::from_message(&rx.message) {
                            self.tracker.apply_mavlink(&u, now_us);
                        }
                    }
                }
            }
        }
    }

    /// Reads the flight controller's link and the state datagrams that came by `now_us`.
    fn receive_state(&mut self, now_us: u64) -> Result<(), CompanionError> {
        self.receive_fc(now_us)?;
        if let Some(src) = self.io.udp_state.as_mut() {
            src.poll(&mut self.tracker, now_us)?;
        }
        Ok(())
    }

    /// The bytes of `setpoint` in the configured protocol, with a heartbeat once a second over MAVLink.
    fn encode(
        &mut self,
        setpoint: &Setpoint,
        state: Option<&VehicleState>,
        now_us: u64,
    ) -> (usize, [u16; LOG_RC_CHANNELS]) {
        let mut rc = [0u16; LOG_RC_CHANNELS];
        let n = match self.cfg.fc.protocol {
            ProtocolConfig::Msp => {
                rc = self.mapper.of_setpoint(setpoint);
                let version = if self.cfg.fc.msp_version == 2 { msp::Version::V2 } else { msp::Version::V1 };
                msp::encode_set_raw_rc(version, &rc, &mut self.tx_buf).unwrap_or(0)
            }
            ProtocolConfig::Mavlink => {
                let (heartbeat, command) = self.tx_buf.split_at_mut(mav::MAX_FRAME_LEN);
                let mut n = 0;
                if self.last_heartbeat_us.is_none_or(|t| now_us >= t + 1_000_000) {
                    self.last_heartbeat_us = Some(now_us);
                    n = self.mav.heartbeat(heartbeat).unwrap_or(0);
                }
                let yaw = state.map_or(0.0, VehicleState::yaw_ned_rad);
                let m = self.mav.setpoint((now_us / 1000) as u32, setpoint, yaw, &self.scaling, command).unwrap_or(0);
                // Heartbeat and command back to back.
                self.tx_buf.copy_within(mav::MAX_FRAME_LEN..mav::MAX_FRAME_LEN + m, n);
                n + m
            }
        };
        (n, rc)
    }

    /// One control period ending at `now_us` (companion clock) that started `late_us` after its
    /// schedule; returns its log record (also written to the log).
    pub fn step(&mut self, now_us: u64, late_us: u32) -> Result<LogRecord, CompanionError> {
        let work_start = Instant::now();
        self.receive_state(now_us)?;
        if let Some(cmd) = self.io.command.as_mut().map(UdpCommand::poll).transpose()?.flatten() {
            self.cmd_world_mps = cmd;
        }
        self.window.poll(self.io.events.as_mut(), now_us)?;
        self.window.date_deliveries(now_us);
        let (counts, stats) = self.window.stack(now_us);
        let state = self.tracker.state();

        let policy_start = Instant::now();
        let acted = state.and_then(|v| {
            let cmd_body = v.command_body_mps(self.cmd_world_mps);
            let mut values = [0f32; MAX_VECTOR];
            let n = self.cfg.model.state_inputs.len();
            v.write_state(self.cfg.model.state_inputs, &mut values[..n]);
            self.policy.step(counts, &mut self.events_q, cmd_body, self.prev_action, &values[..n]).ok()
        });
        let policy_us = policy_start.elapsed().as_micros() as u32;

        let ms = |us: u64| (us / 1000) as u32;
        let now_ms = ms(now_us);
        let link_up = self.io.dry_run
            || self.io.link.is_none()
            || now_us.saturating_sub(self.last_fc_rx_us) <= u64::from(self.cfg.fc.link_timeout_ms) * 1000;
        let hover = CtbrCommand { thrust_mps2: self.cfg.hover_thrust_mps2(), rate_rad_s: [0.0; 3] };
        let inputs = FailsafeInputs {
            now_ms,
            last_events_ms: self.window.last_arrival_us().map(ms),
            last_state_ms: self.tracker.updated_us().map(ms),
            link_up,
            finite: state.is_none() || acted.is_some(),
        };
        let before = self.failsafe.state();
        let decision = self.failsafe.step(&inputs, acted.map_or(hover, |(_, c)| c));
        if let Some(t) = decision.transition {
            self.transitions += 1;
            tracing::warn!(at_ms = t.at_ms, from = ?t.from, to = ?t.to, fault = ?t.fault, "failsafe transition");
        }
        if before != FailsafeState::Nominal && self.failsafe.state() == FailsafeState::Nominal {
            self.policy.reset();
        }
        match (decision.setpoint, acted) {
            (Setpoint::Policy(_), Some((a, _))) => self.prev_action = a,
            _ => self.prev_action = self.scaling.action(&hover).unwrap_or([0.0; 4]),
        }

        let (n, rc_us) = self.encode(&decision.setpoint, state.as_ref(), now_us);
        let mut sent = false;
        if !self.io.dry_run
            && let Some(link) = self.io.link.as_mut()
        {
            match link.send(&self.tx_buf[..n]) {
                Ok(()) => sent = true,
                Err(e) => {
                    self.send_errors += 1;
                    if self.send_errors.is_power_of_two() {
                        tracing::warn!(errors = self.send_errors, "sending to the flight controller: {e}");
                    }
                }
            }
        }

        let (setpoint, thrust_mps2, rate_rad_s) = match decision.setpoint {
            Setpoint::Policy(c) => (SetpointKind::Policy, c.thrust_mps2, c.rate_rad_s),
            Setpoint::Level { thrust_mps2 } => (SetpointKind::Level, thrust_mps2, [0.0; 3]),
            Setpoint::Disarm => (SetpointKind::Disarm, 0.0, [0.0; 3]),
        };
        // Ages as the failsafe sees them: differences of whole milliseconds.
        let age = |t: Option<u64>| t.map_or(u16::MAX, |t| now_ms.saturating_sub(ms(t)).min(65_535) as u16);
        let period_us = self.cfg.period_us();
        let work_us = work_start.elapsed().as_micros() as u32;
        let mut flags = 0;
        for (on, bit) in [
            (work_us > period_us || late_us > period_us, FLAG_DEADLINE_MISSED),
            (link_up, FLAG_LINK_UP),
            (state.is_some(), FLAG_STATE_VALID),
            (sent, FLAG_SENT),
            (state.is_some() && acted.is_none(), FLAG_POLICY_ERROR),
        ] {
            if on {
                flags |= bit;
            }
        }
        let record = LogRecord {
            t_ms: now_ms,
            step: self.step,
            events: stats.accepted,
            events_rejected: stats.outside_frame.saturating_add(stats.outside_window),
            events_age_ms: age(self.window.last_arrival_us()),
            state_age_ms: age(self.tracker.updated_us()),
            failsafe: self.failsafe.state(),
            fault: decision.fault,
            setpoint,
            flags,
            pos_world_m: state.map_or([f32::NAN; 3], |s| s.pos_world_m),
            vel_world_mps: state.map_or([f32::NAN; 3], |s| s.vel_world_mps),
            rpy_rad: state.map_or([f32::NAN; 3], |s| euler_of_rotation(&s.r_world_body)),
            cmd_world_mps: self.cmd_world_mps,
            action: acted.map_or([f32::NAN; 4], |(a, _)| a),
            thrust_mps2,
            rate_rad_s,
            rc_us,
            policy_us,
            work_us,
            late_us,
        };
        self.io.log.write(&record)?;
        self.step += 1;
        Ok(record)
    }
}

impl RunSummary {
    fn add(&mut self, record: &LogRecord) {
        self.steps += 1;
        self.work_us.push(record.work_us);
        self.policy_us.push(record.policy_us);
        if record.flags & FLAG_DEADLINE_MISSED != 0 {
            self.deadline_misses += 1;
        }
        if record.setpoint != SetpointKind::Policy {
            self.failsafe_steps += 1;
        }
    }
}

/// With a lockstep clock, how long to wait for the first tick, and for the next one once ticks came.
const FIRST_TICK_TIMEOUT: Duration = Duration::from_secs(60);
const NEXT_TICK_TIMEOUT: Duration = Duration::from_secs(5);

/// Runs `companion` until `stop` is set or `duration` has passed — at its configured rate on the
/// wall clock, or on each lockstep tick (ending when ticks stop coming) — and returns the summary.
pub fn run(
    companion: &mut Companion<'_>,
    duration: Option<Duration>,
    stop: &AtomicBool,
) -> Result<RunSummary, CompanionError> {
    let mut summary = match companion.cfg.control.clock {
        Clock::Wall => run_wall(companion, duration, stop)?,
        Clock::Lockstep => run_lockstep(companion, duration, stop)?,
    };
    summary.send_errors = companion.send_errors;
    summary.transitions = companion.transitions;
    Ok(summary)
}

fn run_wall(
    companion: &mut Companion<'_>,
    duration: Option<Duration>,
    stop: &AtomicBool,
) -> Result<RunSummary, CompanionError> {
    let period = Duration::from_micros(u64::from(companion.cfg.period_us()));
    let start = Instant::now();
    let mut summary = RunSummary::default();
    let mut k: u32 = 1;
    while !stop.load(Ordering::Relaxed) {
        let due = start + period * k;
        if duration.is_some_and(|d| due.duration_since(start) > d) {
            break;
        }
        if let Some(wait) = due.checked_duration_since(Instant::now()) {
            std::thread::sleep(wait);
        }
        let now = Instant::now();
        let late = now.saturating_duration_since(due);
        let record = companion.step(now.duration_since(start).as_micros() as u64, late.as_micros() as u32)?;
        summary.add(&record);
        // Periods that are already over are skipped, not run back to back.
        let elapsed = Instant::now().duration_since(start);
        k = k.max((elapsed.as_micros() / period.as_micros()) as u32) + 1;
    }
    Ok(summary)
}

fn run_lockstep(
    companion: &mut Companion<'_>,
    duration: Option<Duration>,
    stop: &AtomicBool,
) -> Result<RunSummary, CompanionError> {
    let start = Instant::now();
    let mut last_tick = start;
    let mut now_us = 0;
    let mut summary = RunSummary::default();
    let mut waited_for_state = false;
    while !stop.load(Ordering::Relaxed) && duration.is_none_or(|d| start.elapsed() < d) {
        companion.window.poll(companion.io.events.as_mut(), now_us)?;
        let Some(tick_us) = companion.io.events.take_tick() else {
            if companion.io.events.ended() {
                tracing::info!(steps = summary.steps, "the simulator ended the stream: done");
                break;
            }
            let timeout = if summary.steps == 0 { FIRST_TICK_TIMEOUT } else { NEXT_TICK_TIMEOUT };
            if last_tick.elapsed() > timeout {
                let what = if waited_for_state { "with a state " } else { "" };
                tracing::info!(steps = summary.steps, "no lockstep tick {what}for {timeout:?}: done");
                break;
            }
            std::thread::sleep(Duration::from_micros(100));
            continue;
        };
        // A repeated or stale tick (a simulator waiting for our first answer) is not a new window.
        if summary.steps > 0 && tick_us <= now_us {
            continue;
        }
        // The simulator repeats its first tick until answered: the first window is the first tick
        // that finds a state (one sent before we bound our socket is lost), as every later one does.
        if summary.steps == 0 {
            companion.receive_state(tick_us)?;
            if companion.tracker.state().is_none() {
                if !waited_for_state {
                    tracing::info!(tick_us, "a lockstep tick before any state: waiting for its repeat");
                    waited_for_state = true;
                }
                continue;
            }
        }
        last_tick = Instant::now();
        now_us = tick_us;
        companion.window.date_deliveries(tick_us);
        summary.add(&companion.step(tick_us, 0)?);
    }
    Ok(summary)
}
