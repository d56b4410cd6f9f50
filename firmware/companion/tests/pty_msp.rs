//! End to end: the `evpilot-companion` binary replays an AEDAT4 recording, reads state datagrams
//! over UDP and sends MSP to a flight controller on the other end of a pseudo-terminal — this test,
//! which decodes every frame, acknowledges it as Betaflight does, and stops sending state after 1.5 s.
//! The command stream must be valid MSP at the control rate, match the flight log record for record
//! and follow core's RC mapping of the logged action, and the failsafe must level the vehicle in
//! the period the state goes stale.

use std::io::{Read, Write};
use std::net::UdpSocket;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use evpilot_companion::config::CompanionConfig;
use evpilot_companion::events::aedat4;
use evpilot_companion::state::encode_datagram;
use evpilot_companion::vehicle::VehicleState;
use evpilot_core::blob::crc32;
use evpilot_core::event_stack::Event;
use evpilot_core::failsafe::{FailsafeState, Fault, Setpoint};
use evpilot_core::flight_log::{self, FLAG_LINK_UP, FLAG_SENT, FLAG_STATE_VALID, LogHeader, Protocol, SetpointKind};
use evpilot_core::msp::{self, Direction, MSP_SET_RAW_RC, Version};
use evpilot_core::wire::encode_command;
use serialport::{SerialPort, TTYPort};

const GOLDEN_BLOB: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../core/tests/golden/tiny-student.evb");

/// A bar sweeping across a 48×36 sensor: ON events at its leading edge, OFF at its trailing edge.
fn sweeping_bar(duration_us: u64) -> Vec<Event> {
    let mut events = Vec::new();
    let mut t = 0;
    while t < duration_us {
        let x = ((t / 2_000) % 48) as u16;
        for y in 0..36u16 {
            events.push(Event { x, y, t_us: t + u64::from(y), positive: true });
            events.push(Event { x: (x + 40) % 48, y, t_us: t + u64::from(y) + 50, positive: false });
        }
        t += 500;
    }
    events
}

fn free_udp_port() -> u16 {
    UdpSocket::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

fn config(dir: &Path, pty: &str, state_port: u16) -> String {
    format!(
        r#"
[platform]
mass_kg = 0.752
thrust_max_total_n = 34.0
rate_max_rad_s = [6.0, 6.0, 2.0]

[model]
state_inputs = "full"

[control]
rate_hz = 50
command_world_mps = [6.0, 0.0, 0.0]

[events]
source = "aedat4"
path = "{}"
sensor_width = 48
sensor_height = 36
downsample = 3
bins = 2

[state]
source = "udp"
bind = "127.0.0.1:{state_port}"

[fc]
protocol = "msp"
transport = "serial"
port = "{pty}"
link_timeout_ms = 200

[failsafe]
stale_events_ms = 60
stale_state_ms = 60
recover_ms = 100

[log]
path = "{}"
"#,
        dir.join("bar.aedat4").display(),
        dir.join("flight.evlog").display()
    )
}

/// The flight-controller side: decodes requests, acknowledges each `SET_RAW_RC`, returns the channels.
fn flight_controller(mut master: TTYPort, done: Arc<AtomicBool>) -> (Vec<[u16; 8]>, msp::DecoderStats) {
    master.set_timeout(Duration::from_millis(20)).unwrap();
    let mut dec = msp::Decoder::<256>::new();
    let mut frames = Vec::new();
    let mut buf = [0u8; 1024];
    let mut ack = [0u8; 16];
    let ack_len = msp::Frame {
        version: Version::V1,
        direction: Direction::Response,
        flags: 0,
        command: MSP_SET_RAW_RC,
        payload: &[],
    }
    .encode(&mut ack)
    .unwrap();
    while !done.load(Ordering::Relaxed) {
        let n = match master.read(&mut buf) {
            Ok(n) => n,
            // Timeouts, and EIO while no one holds the other end open yet.
            Err(_) => {
                std::thread::sleep(Duration::from_millis(2));
                continue;
            }
        };
        for &b in &buf[..n] {
            let mut got = None;
            if let Some(Ok(f)) = dec.push(b) {
                assert_eq!((f.direction, f.command), (Direction::Request, MSP_SET_RAW_RC));
                let mut ch = [0u16; 8];
                assert_eq!(msp::parse_raw_rc(f.payload, &mut ch), Some(8));
                got = Some(ch);
            }
            if let Some(ch) = got {
                frames.push(ch);
                let _ = master.write_all(&ack[..ack_len]);
            }
        }
    }
    (frames, dec.stats())
}

fn hover_state() -> VehicleState {
    VehicleState {
        pos_world_m: [2.0, 50.0, 2.0],
        vel_world_mps: [0.5, 0.0, 0.0],
        r_world_body: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        omega_body_rad_s: [0.0; 3],
    }
}

#[test]
fn the_companion_flies_msp_over_a_pty_and_levels_when_the_state_goes_stale() {
    let dir: PathBuf = std::env::temp_dir().join(format!("evpilot-companion-pty-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    aedat4::write(&dir.join("bar.aedat4"), 48, 36, &sweeping_bar(4_000_000), 10_000).unwrap();
    let (master, slave) = TTYPort::pair().unwrap();
    let pty = slave.name().unwrap();
    drop(slave);
    let state_port = free_udp_port();
    let cfg_text = config(&dir, &pty, state_port);
    std::fs::write(dir.join("companion.toml"), &cfg_text).unwrap();

    let done = Arc::new(AtomicBool::new(false));
    let fc = std::thread::spawn({
        let done = done.clone();
        move || flight_controller(master, done)
    });
    let state_done = Arc::new(AtomicBool::new(false));
    let sender = std::thread::spawn({
        let done = state_done.clone();
        move || {
            let tx = UdpSocket::bind("127.0.0.1:0").unwrap();
            let start = Instant::now();
            while !done.load(Ordering::Relaxed) && start.elapsed() < Duration::from_millis(1500) {
                let t_us = start.elapsed().as_micros() as u64;
                tx.send_to(&encode_datagram(t_us, &hover_state(), [1.0, 0.0, 0.0, 0.0]), ("127.0.0.1", state_port))
                    .unwrap();
                std::thread::sleep(Duration::from_millis(10));
            }
        }
    });
    let out = Command::new(env!("CARGO_BIN_EXE_evpilot-companion"))
        .args(["--config", dir.join("companion.toml").to_str().unwrap(), "--blob", GOLDEN_BLOB, "--duration-s", "3"])
        .output()
        .unwrap();
    state_done.store(true, Ordering::Relaxed);
    sender.join().unwrap();
    std::thread::sleep(Duration::from_millis(100));
    done.store(true, Ordering::Relaxed);
    let (frames, stats) = fc.join().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    assert!(stdout.contains("periods"), "{stdout}");

    // Valid MSP at the control rate (3 s at 50 Hz, less what a loaded machine skips).
    assert_eq!((stats.bad_checksums, stats.oversize), (0, 0));
    assert!((100..=151).contains(&frames.len()), "{} frames", frames.len());
    assert!(frames.iter().flatten().all(|us| (1000..=2000).contains(us)));

    // The log: one record per frame, the same channel values, in order.
    let bytes = std::fs::read(dir.join("flight.evlog")).unwrap();
    let header = LogHeader::decode(&bytes).unwrap();
    assert_eq!(
        (header.blob_crc, header.control_hz, header.protocol),
        (crc32(&std::fs::read(GOLDEN_BLOB).unwrap()), 50, Protocol::Msp)
    );
    let records: Vec<_> = flight_log::records(&bytes).map(Result::unwrap).collect();
    // The frame of the very last period can be lost with the PTY's hang-up when the companion exits
    // (Linux drops what the master has not read yet); every other one arrives.
    assert!(
        records.len() == frames.len() || records.len() == frames.len() + 1,
        "{} vs {}",
        records.len(),
        frames.len()
    );
    for (r, f) in records.iter().zip(&frames) {
        assert_eq!(&r.rc_us, f, "step {}", r.step);
    }

    // While the state is fresh the policy flies, on events, and the frames follow core's mapping of
    // the logged action; the link stays up on the acknowledgements.
    let cfg = CompanionConfig::from_toml_str(&cfg_text).unwrap();
    let (mapper, scaling) = (cfg.rc_mapper(), cfg.scaling());
    let flying: Vec<_> = records.iter().filter(|r| r.setpoint == SetpointKind::Policy).collect();
    assert!(flying.len() >= 40, "{} policy periods", flying.len());
    for r in &flying {
        assert!(r.events > 0 && r.flags & FLAG_STATE_VALID != 0, "{r:?}");
        assert!(r.action.iter().all(|a| (-1.0..=1.0).contains(a)), "{:?}", r.action);
        let cmd = scaling.command(r.action).unwrap();
        assert_eq!(mapper.of_setpoint(&Setpoint::Policy(cmd)), r.rc_us, "step {}", r.step);
    }
    assert!(records.iter().all(|r| r.flags & FLAG_LINK_UP != 0), "acknowledged frames keep the link up");

    // The state stops at 1.5 s: the period that sees it older than 60 ms sends the level setpoint
    // (angle mode on, arm on), and it stays so.
    let stale =
        records.iter().position(|r| r.state_age_ms > 60 && r.state_age_ms != u16::MAX).expect("the state went stale");
    for r in &records[stale..] {
        assert_ne!(r.failsafe, FailsafeState::Nominal, "step {}", r.step);
        assert_eq!((r.setpoint, r.fault), (SetpointKind::Level, Some(Fault::StaleState)), "step {}", r.step);
        assert_eq!((r.rc_us[4], r.rc_us[5]), (2000, 2000), "armed, angle mode");
    }
    assert!(records[..stale].iter().rev().take(5).all(|r| r.setpoint == SetpointKind::Policy));
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `--dry-run` without a flight controller: the loop runs and logs its commands, none is sent, and
/// the missing link is no fault. A command datagram halfway changes the commanded velocity.
#[test]
fn a_dry_run_logs_commands_without_a_flight_controller() {
    let dir: PathBuf = std::env::temp_dir().join(format!("evpilot-companion-dry-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    aedat4::write(&dir.join("bar.aedat4"), 48, 36, &sweeping_bar(2_000_000), 10_000).unwrap();
    let state_port = free_udp_port();
    let command_port = free_udp_port();
    let cfg_text = config(&dir, "/dev/evpilot-no-such-port", state_port)
        .replace("[control]\n", &format!("[control]\ncommand_bind = \"127.0.0.1:{command_port}\"\n"));
    std::fs::write(dir.join("companion.toml"), &cfg_text).unwrap();
    let sender = std::thread::spawn(move || {
        let tx = UdpSocket::bind("127.0.0.1:0").unwrap();
        let start = Instant::now();
        while start.elapsed() < Duration::from_millis(1200) {
            let t_us = start.elapsed().as_micros() as u64;
            let bytes = encode_datagram(t_us, &hover_state(), [1.0, 0.0, 0.0, 0.0]);
            tx.send_to(&bytes, ("127.0.0.1", state_port)).unwrap();
            if start.elapsed() > Duration::from_millis(500) {
                tx.send_to(&encode_command(t_us, [3.0, 0.5, 0.0]), ("127.0.0.1", command_port)).unwrap();
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    });
    let out = Command::new(env!("CARGO_BIN_EXE_evpilot-companion"))
        .args(["--config", dir.join("companion.toml").to_str().unwrap(), "--blob", GOLDEN_BLOB])
        .args(["--duration-s", "1", "--dry-run"])
        .output()
        .unwrap();
    sender.join().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("dry run without a flight-controller link"), "{stderr}");
    let bytes = std::fs::read(dir.join("flight.evlog")).unwrap();
    assert_eq!(LogHeader::decode(&bytes).unwrap().protocol, Protocol::None);
    let records: Vec<_> = flight_log::records(&bytes).map(Result::unwrap).collect();
    assert!(records.len() >= 30, "{} records", records.len());
    assert!(records.iter().all(|r| r.flags & FLAG_SENT == 0 && r.flags & FLAG_LINK_UP != 0));
    assert!(records.iter().any(|r| r.setpoint == SetpointKind::Policy), "the policy flies (on paper)");
    let commands: Vec<[f32; 3]> = records.iter().map(|r| r.cmd_world_mps).collect();
    let switch = commands.iter().position(|c| *c == [3.0, 0.5, 0.0]).expect("the UDP command arrived");
    assert!(switch > 5 && commands[..switch].iter().all(|c| *c == [6.0, 0.0, 0.0]), "the config's until then");
    assert!(commands[switch..].iter().all(|c| *c == [3.0, 0.5, 0.0]), "and it holds");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A live camera source: without the `live-camera` feature the binary says how to build one that has
/// it; with it and no camera plugged in, the driver's error says what to check.
#[test]
fn a_live_camera_source_fails_clearly_without_its_feature_or_a_camera() {
    let dir: PathBuf = std::env::temp_dir().join(format!("evpilot-companion-live-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cfg_text = config(&dir, "/dev/evpilot-no-such-port", free_udp_port())
        .replace("source = \"aedat4\"", "source = \"live\"\nserial = \"00000000\"");
    std::fs::write(dir.join("companion.toml"), &cfg_text).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_evpilot-companion"))
        .args(["--config", dir.join("companion.toml").to_str().unwrap(), "--blob", GOLDEN_BLOB])
        .args(["--duration-s", "1", "--dry-run"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    let expected =
        if cfg!(feature = "live-camera") { "is a supported camera plugged in" } else { "--features live-camera" };
    assert!(stderr.contains(expected), "{stderr}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// SIGINT (or SIGTERM) ends the loop at the next period: the process exits cleanly, prints its
/// summary, and the flight log holds every period it reports.
#[test]
fn a_signal_stops_the_loop_cleanly_with_the_log_complete() {
    for signal in ["-INT", "-TERM"] {
        let dir: PathBuf =
            std::env::temp_dir().join(format!("evpilot-companion-signal{signal}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        aedat4::write(&dir.join("bar.aedat4"), 48, 36, &sweeping_bar(500_000), 10_000).unwrap();
        let cfg_text = config(&dir, "/dev/evpilot-no-such-port", free_udp_port())
            .replace("sensor_width = 48\n", "sensor_width = 48\nrepeat = true\n");
        std::fs::write(dir.join("companion.toml"), &cfg_text).unwrap();
        // No duration: without the signal it would fly the looping recording for ever.
        let mut child = Command::new(env!("CARGO_BIN_EXE_evpilot-companion"))
            .args(["--config", dir.join("companion.toml").to_str().unwrap(), "--blob", GOLDEN_BLOB, "--dry-run"])
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let log = dir.join("flight.evlog");
        let start = Instant::now();
        while std::fs::read(&log).map_or(0, |b| flight_log::records(&b).count()) < 20 {
            assert!(start.elapsed() < Duration::from_secs(20), "the companion flies");
            std::thread::sleep(Duration::from_millis(20));
        }
        let kill = Command::new("kill").args([signal, &child.id().to_string()]).status().unwrap();
        assert!(kill.success());
        let start = Instant::now();
        while child.try_wait().unwrap().is_none() {
            assert!(start.elapsed() < Duration::from_secs(5), "{signal} stops the loop within a period or so");
            std::thread::sleep(Duration::from_millis(10));
        }
        let out = child.wait_with_output().unwrap();
        let (stdout, stderr) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
        assert!(out.status.success(), "{signal}: {stderr}");
        assert!(stderr.contains("stopped by SIGINT/SIGTERM"), "{stderr}");
        let periods: usize = stdout.split(" periods").next().and_then(|n| n.trim().parse().ok()).expect("summary");
        let records = flight_log::records(&std::fs::read(&log).unwrap()).map(Result::unwrap).count();
        assert!(periods >= 20 && records == periods, "{signal}: {periods} periods reported, {records} logged");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
