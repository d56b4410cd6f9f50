//! Our simulated flight controller behind Betaflight SITL's UDP protocol ([`crate::sitl`]), so the
//! bridge of [`crate::sitl_bridge`] is tested (and CI runs) without Betaflight: state packets in, RC
//! packets in, motor packets out, one motor packet per state packet (as the SITL answers each state
//! packet with a PID loop). Inside, [`SimulatedFc`]'s receiver, failsafe, rates, rate PID and mixer,
//! whose rotor setpoints leave as Betaflight-ordered motor outputs.

use std::io::{self, ErrorKind};
use std::net::{SocketAddr, UdpSocket};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::Duration;

use evpilot_sim::dynamics::{QuadModel, QuadState};

use evpilot_sim::EnvModel;

use crate::HilError;
use crate::fc::{FcConfig, FcMode, SimulatedFc};
use crate::rate_pid::InnerLoop;
use crate::sitl::{Conventions, FDM_PACKET_LEN, FdmPacket, MotorOrder, RC_PACKET_LEN, RcPacket};
use crate::sitl_bridge::{BridgeConfig, SitlAddrs, SitlBridge};

/// What a served session saw.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SitlFcStats {
    /// State packets answered.
    pub state_packets: u64,
    /// RC packets taken.
    pub rc_packets: u64,
    /// Datagrams of the wrong size, ignored.
    pub malformed: u64,
}

/// The simulated FC on its sockets.
pub struct SitlFc {
    fc: SimulatedFc,
    model: QuadModel,
    order: MotorOrder,
    conv: Conventions,
    state_rx: UdpSocket,
    rc_rx: UdpSocket,
    motor_to: SocketAddr,
    stats: SitlFcStats,
}

impl SitlFc {
    /// Binds the state and RC sockets (`state_addr`, `rc_addr`; port 0 picks a free one) and sends
    /// motor packets to `motor_to`.
    pub fn bind(
        fc: FcConfig,
        model: &QuadModel,
        conv: Conventions,
        (state_addr, rc_addr): (SocketAddr, SocketAddr),
        motor_to: SocketAddr,
    ) -> io::Result<Self> {
        let order = MotorOrder::of(model).map_err(io::Error::other)?;
        let state_rx = UdpSocket::bind(state_addr)?;
        state_rx.set_read_timeout(Some(Duration::from_millis(50)))?;
        let rc_rx = UdpSocket::bind(rc_addr)?;
        rc_rx.set_nonblocking(true)?;
        Ok(Self {
            fc: SimulatedFc::new(fc),
            model: model.clone(),
            order,
            conv,
            state_rx,
            rc_rx,
            motor_to,
            stats: SitlFcStats::default(),
        })
    }

    /// The bound state and RC addresses.
    pub fn addrs(&self) -> io::Result<(SocketAddr, SocketAddr)> {
        Ok((self.state_rx.local_addr()?, self.rc_rx.local_addr()?))
    }

    /// The flight controller's mode.
    pub fn mode(&self) -> FcMode {
        self.fc.mode()
    }

    /// Answers state packets until `stop` is set; returns what it saw.
    pub fn serve(&mut self, stop: &AtomicBool) -> io::Result<SitlFcStats> {
        let mut buf = [0u8; 512];
        while !stop.load(Ordering::Relaxed) {
            let (n, _) = match self.state_rx.recv_from(&mut buf) {
                Ok(got) => got,
                Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => continue,
                Err(e) => return Err(e),
            };
            let Some(pkt) = (n == FDM_PACKET_LEN).then(|| FdmPacket::from_bytes(&buf[..n])).flatten() else {
                self.stats.malformed += 1;
                continue;
            };
            let now_ms = (pkt.timestamp_s * 1e3).round().max(0.0) as u32;
            self.take_rc(now_ms)?;
            let servo = self.motor_outputs(&pkt, now_ms);
            self.state_rx.send_to(&servo.to_bytes(), self.motor_to)?;
            self.stats.state_packets += 1;
        }
        Ok(self.stats)
    }

    /// Every RC packet waiting, the last one winning.
    fn take_rc(&mut self, now_ms: u32) -> io::Result<()> {
        let mut buf = [0u8; 128];
        loop {
            match self.rc_rx.recv_from(&mut buf) {
                Ok((n, _)) => match (n == RC_PACKET_LEN).then(|| RcPacket::from_bytes(&buf[..n])).flatten() {
                    Some(rc) => {
                        self.fc.receive_channels(&rc.channels_us, now_ms);
                        self.stats.rc_packets += 1;
                    }
                    None => self.stats.malformed += 1,
                },
                Err(e) if e.kind() == ErrorKind::WouldBlock => return Ok(()),
                Err(e) => return Err(e),
            }
        }
    }

    /// The FC's loop on one state packet: receiver and rates, then its rate PID and mixer.
    fn motor_outputs(&mut self, pkt: &FdmPacket, now_ms: u32) -> crate::sitl::ServoPacket {
        let (omega_body_rad_s, att_world_body) = self.conv.rates_and_attitude(pkt);
        let quad = QuadState { omega_body_rad_s, att_world_body, ..QuadState::default() };
        let cmd = self.fc.update(now_ms, &quad);
        let omega = self.fc.rotors_rad_s(&self.model, &cmd, &quad);
        self.order.servo_of(omega, self.model.omega_range_rad_s())
    }
}

/// A bridge and our simulated FC on free loopback ports, the FC serving in its own thread until this
/// is dropped: the whole SITL loop without Betaflight.
pub struct LoopbackSitl {
    bridge: SitlBridge,
    stop: Arc<AtomicBool>,
    server: Option<JoinHandle<io::Result<SitlFcStats>>>,
}

impl LoopbackSitl {
    /// Starts the FC with the settings of `cfg.fc` on `model`'s platform.
    pub fn start(model: &EnvModel, cfg: BridgeConfig) -> Result<Self, HilError> {
        let any = SocketAddr::from(([127, 0, 0, 1], 0));
        let io = |e: io::Error| HilError::Process(format!("simulated SITL FC: {e}"));
        let unbound = SitlBridge::bind(model, SitlAddrs { fc_state: any, fc_rc: any, motors: any }, cfg)?;
        let (fc_cfg, _) = cfg.fc.msp(model);
        let mut fc =
            SitlFc::bind(fc_cfg, &model.quad, cfg.conventions, (any, any), unbound.addrs().motors).map_err(io)?;
        let (fc_state, fc_rc) = fc.addrs().map_err(io)?;
        let stop = Arc::new(AtomicBool::new(false));
        let server = {
            let stop = Arc::clone(&stop);
            std::thread::spawn(move || fc.serve(&stop))
        };
        Ok(Self { bridge: unbound.retarget(fc_state, fc_rc), stop, server: Some(server) })
    }

    /// The bridge to fly through.
    pub fn bridge(&self) -> &SitlBridge {
        &self.bridge
    }

    /// Stops the FC and returns what it saw.
    pub fn finish(mut self) -> Result<SitlFcStats, HilError> {
        self.stop.store(true, Ordering::Relaxed);
        let server = self.server.take().ok_or_else(|| HilError::Process("simulated SITL FC already stopped".into()))?;
        server
            .join()
            .map_err(|_| HilError::Process("simulated SITL FC panicked".into()))?
            .map_err(|e| HilError::Process(format!("simulated SITL FC: {e}")))
    }
}

impl Drop for LoopbackSitl {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(server) = self.server.take() {
            // The FC's own error, if any, was the flight's; nothing is left to report it to here.
            let _ = server.join();
        }
    }
}
