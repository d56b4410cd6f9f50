//! End to end over MAVLink: the `evpilot-companion` binary talks UDP to a flight controller played
//! by this test, which streams `HEARTBEAT`, `ATTITUDE` and `LOCAL_POSITION_NED` (NED, yawed 0.3 rad)
//! and goes silent after 1.5 s. The companion must fly on that state (converted to the
//! world frame), send `SET_ATTITUDE_TARGET` with FRD rates and normalised thrust plus a 1 Hz
//! heartbeat, and level at the held yaw once the link is lost, then descend.

use std::net::UdpSocket;
use std::path::PathBuf;
use std::process::Command;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use evpilot_companion::events::aedat4;
use evpilot_core::event_stack::Event;
use evpilot_core::failsafe::{FailsafeState, Fault};
use evpilot_core::flight_log::{self, LogHeader, Protocol, SetpointKind};
use evpilot_core::mav::{MavDecoder, MavMessage, Received};
use mavlink::dialects::common::{
    ATTITUDE_DATA, HEARTBEAT_DATA, LOCAL_POSITION_NED_DATA, MavAutopilot, MavModeFlag, MavState, MavType,
};
use mavlink::{MAVLinkV2MessageRaw, MavHeader};

const GOLDEN_BLOB: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../core/tests/golden/tiny-student.evb");
const YAW_NED_RAD: f32 = 0.3;

fn frame(seq: u8, msg: &MavMessage) -> Vec<u8> {
    let mut raw = MAVLinkV2MessageRaw::new();
    raw.serialize_message(MavHeader { system_id: 1, component_id: 1, sequence: seq }, msg);
    raw.raw_bytes().to_vec()
}

/// What the companion sent, in arrival order.
#[derive(Default)]
struct Sent {
    heartbeats: Vec<(u32, u8, MavType)>,
    targets: Vec<mavlink::dialects::common::SET_ATTITUDE_TARGET_DATA>,
}

fn flight_controller(sock: UdpSocket, companion: String, done: Arc<AtomicBool>) -> Sent {
    sock.set_read_timeout(Some(Duration::from_millis(5))).unwrap();
    let start = Instant::now();
    let mut dec = MavDecoder::new();
    let mut got = Sent::default();
    let mut seq = 0u8;
    let mut next_tx = Duration::ZERO;
    let mut buf = [0u8; 2048];
    while !done.load(Ordering::Relaxed) {
        if start.elapsed() >= next_tx {
            next_tx += Duration::from_millis(20);
            let t = start.elapsed().as_millis() as u32;
            let mut msgs = vec![
                MavMessage::ATTITUDE(ATTITUDE_DATA {
                    time_boot_ms: t,
                    roll: 0.0,
                    pitch: 0.0,
                    yaw: YAW_NED_RAD,
                    rollspeed: 0.0,
                    pitchspeed: 0.0,
                    yawspeed: 0.0,
                }),
                MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
                    time_boot_ms: t,
                    x: 2.0,
                    y: -50.0,
                    z: -2.0,
                    vx: 0.5,
                    vy: 0.0,
                    vz: 0.0,
                }),
            ];
            msgs.push(MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                custom_mode: 0,
                mavtype: MavType::MAV_TYPE_QUADROTOR,
                autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
                base_mode: MavModeFlag::empty(),
                system_status: MavState::MAV_STATE_ACTIVE,
                mavlink_version: 3,
            }));
            // After 1.5 s the flight controller is silent (the link is lost).
            if start.elapsed() >= Duration::from_millis(1500) {
                msgs.clear();
            }
            for m in &msgs {
                seq = seq.wrapping_add(1);
                // The companion may not be bound yet.
                let _ = sock.send_to(&frame(seq, m), companion.as_str());
            }
        }
        let Ok(n) = sock.recv(&mut buf) else { continue };
        for &b in &buf[..n] {
            match dec.push(b) {
                Some(Ok(Received { system_id, component_id, message: MavMessage::HEARTBEAT(h) })) => {
                    got.heartbeats.push((system_id, component_id, h.mavtype));
                }
                Some(Ok(Received { message: MavMessage::SET_ATTITUDE_TARGET(m), .. })) => got.targets.push(m),
                Some(Ok(other)) => panic!("unexpected {other:?}"),
                Some(Err(e)) => panic!("bad frame from the companion: {e}"),
                None => {}
            }
        }
    }
    got
}

#[test]
fn the_companion_flies_mavlink_over_udp_and_levels_when_the_link_is_lost() {
    let dir: PathBuf = std::env::temp_dir().join(format!("evpilot-companion-mav-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let events: Vec<Event> = (0..200_000u64)
        .map(|i| Event { x: (i * 7 % 48) as u16, y: (i * 5 % 36) as u16, t_us: i * 20, positive: i % 2 == 0 })
        .collect();
    aedat4::write(&dir.join("noise.aedat4"), 48, 36, &events, 10_000).unwrap();
    let fc_sock = UdpSocket::bind("127.0.0.1:0").unwrap();
    let fc_addr = fc_sock.local_addr().unwrap().to_string();
    let companion_addr = format!("127.0.0.1:{}", evpilot_hil::process::free_udp_port().unwrap());
    let cfg = format!(
        r#"
[platform]
mass_kg = 0.752
thrust_max_total_n = 34.0
rate_max_rad_s = [6.0, 6.0, 2.0]

[events]
source = "aedat4"
path = "{}"
sensor_width = 48
sensor_height = 36
bins = 2

[state]
source = "mavlink"

[fc]
protocol = "mavlink"
transport = "udp"
bind = "{companion_addr}"
remote = "{fc_addr}"
link_timeout_ms = 200

[failsafe]
recover_ms = 100

[log]
path = "{}"
"#,
        dir.join("noise.aedat4").display(),
        dir.join("flight.evlog").display()
    );
    std::fs::write(dir.join("companion.toml"), cfg).unwrap();
    let done = Arc::new(AtomicBool::new(false));
    let fc = std::thread::spawn({
        let done = done.clone();
        move || flight_controller(fc_sock, companion_addr, done)
    });
    let out = Command::new(env!("CARGO_BIN_EXE_evpilot-companion"))
        .args(["--config", dir.join("companion.toml").to_str().unwrap(), "--blob", GOLDEN_BLOB, "--duration-s", "3"])
        .output()
        .unwrap();
    std::thread::sleep(Duration::from_millis(100));
    done.store(true, Ordering::Relaxed);
    let got = fc.join().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));

    // A 1 Hz heartbeat as an onboard computer, and one attitude target per period.
    assert!((2..=4).contains(&got.heartbeats.len()), "{} heartbeats", got.heartbeats.len());
    assert!(got.heartbeats.iter().all(|&h| h == (1, 191, MavType::MAV_TYPE_ONBOARD_CONTROLLER)));
    let bytes = std::fs::read(dir.join("flight.evlog")).unwrap();
    assert_eq!(LogHeader::decode(&bytes).unwrap().protocol, Protocol::Mavlink);
    let records: Vec<_> = flight_log::records(&bytes).map(Result::unwrap).collect();
    assert!((100..=151).contains(&records.len()), "{} records", records.len());
    assert_eq!(got.targets.len(), records.len());

    // The MAVLink state, in the world frame: 2 m up, yawed −0.3 rad (z up).
    let flying: Vec<_> = records.iter().zip(&got.targets).filter(|(r, _)| r.setpoint == SetpointKind::Policy).collect();
    assert!(flying.len() >= 40, "{} policy periods", flying.len());
    let max_thrust = 34.0 / 0.752;
    for (r, m) in &flying {
        assert_eq!(r.pos_world_m, [2.0, 50.0, 2.0]);
        assert!((r.rpy_rad[2] + YAW_NED_RAD).abs() < 1e-5, "{:?}", r.rpy_rad);
        assert_eq!(m.type_mask.bits(), 128);
        assert_eq!(
            [m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate],
            [r.rate_rad_s[0], -r.rate_rad_s[1], -r.rate_rad_s[2]]
        );
        assert!((m.thrust - (r.thrust_mps2 / max_thrust).clamp(0.0, 1.0)).abs() < 1e-6);
    }

    // Silence from 1.5 s: once 200 ms pass without a frame, every period levels at the held yaw (the
    // last state is kept: stale, but the link is the first fault).
    let lost = records.iter().position(|r| r.fault == Some(Fault::LinkLost)).expect("the link was lost");
    assert!(records[lost].t_ms >= 1_600, "lost at {} ms", records[lost].t_ms);
    for (r, m) in records[lost..].iter().zip(&got.targets[lost..]) {
        assert_eq!(r.setpoint, SetpointKind::Level, "step {}", r.step);
        assert_eq!(m.type_mask.bits(), 7, "attitude, rates ignored");
        assert!((m.q[0] - (YAW_NED_RAD / 2.0).cos()).abs() < 1e-5 && (m.q[3] - (YAW_NED_RAD / 2.0).sin()).abs() < 1e-5);
        // Hover thrust for the level hold (1 s), then 90 % of it to descend.
        let thrust = if r.failsafe == FailsafeState::Level { 9.81 } else { 0.9 * 9.81 };
        assert_ne!(r.failsafe, FailsafeState::Nominal);
        assert!((m.thrust - thrust / max_thrust).abs() < 1e-5, "step {}: {} in {:?}", r.step, m.thrust, r.failsafe);
    }
    assert!(records[lost..].iter().any(|r| r.failsafe == FailsafeState::Descend), "level hold, then descent");
    std::fs::remove_dir_all(&dir).unwrap();
}
