//! End-to-end tests of the `evpilot` binary: real processes, real files.

use std::path::Path;
use std::process::Command;

fn evpilot(args: &[&str], cwd: &Path) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_evpilot")).args(args).current_dir(cwd).output().unwrap()
}

fn workspace() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().parent().unwrap()
}

fn tmp(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("evpilot-cli-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn sim_writes_a_deterministic_trajectory_and_a_plot() {
    let d = tmp("sim");
    let cfg = workspace().join("configs/quick.toml");
    let run = |out: &str| {
        let o = evpilot(&["sim", "--config", cfg.to_str().unwrap(), "--seed", "7", "--steps", "300", "--out", out], &d);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        String::from_utf8(o.stdout).unwrap()
    };
    let printed = run("a");
    run("b");
    assert!(printed.contains("steps"), "{printed}");
    let a = std::fs::read(d.join("a/trajectory.csv")).unwrap();
    assert_eq!(a, std::fs::read(d.join("b/trajectory.csv")).unwrap());
    let text = String::from_utf8(a).unwrap();
    let rows = text.lines().count();
    assert!(rows > 2 && rows <= 302, "{rows} rows");
    assert!(text.starts_with("t_s,x_m,y_m,z_m"));
    let svg = std::fs::read_to_string(d.join("a/topdown.svg")).unwrap();
    assert!(svg.starts_with("<svg") && (svg.contains("<polyline") || svg.contains("<path")), "not an SVG plot");
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn bad_config_values_give_an_error_naming_the_field() {
    let d = tmp("badcfg");
    let bad = d.join("bad.toml");
    std::fs::write(&bad, "name = \"x\"\nseed = 1\n[sim.quad]\nmass_kg = 0.0\n").unwrap();
    let o = evpilot(&["sim", "--config", bad.to_str().unwrap()], &d);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("sim.quad.mass_kg") && err.contains("> 0"), "{err}");

    std::fs::write(&bad, "name = \"x\"\nseed = 1\n[sim.world]\ntree_densty_per_m2 = [0.1, 0.2]\n").unwrap();
    let o = evpilot(&["sim", "--config", bad.to_str().unwrap()], &d);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("tree_densty_per_m2"));

    // 48×36 px at the default downsampling of 3: 12×16 event stacks, 1×1 at the encoder's end.
    let small = "name = \"x\"\nseed = 1\n[sim.camera]\nwidth_px = 48\nheight_px = 36\n[offline]\nbatch_sequences = 2\n";
    std::fs::write(&bad, small).unwrap();
    let o = evpilot(&["sim", "--config", bad.to_str().unwrap()], &d);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("offline.batch_sequences = 2") && err.contains("(1×1 on 12×16 event stacks)"), "{err}");
    std::fs::remove_dir_all(&d).unwrap();
}

/// The conversion settings both event-conversion runs share.
const EVENTS_ARGS: &[&str] = &["events", "--fps", "1000", "--bins", "2", "--window-ms", "10", "--downsample", "2"];

fn write_npy_f32(path: &Path, shape: &[u64], data: &[f32]) {
    use npyz::WriterBuilder;
    let f = std::fs::File::create(path).unwrap();
    let mut w =
        npyz::WriteOptions::new().default_dtype().shape(shape).writer(std::io::BufWriter::new(f)).begin_nd().unwrap();
    w.extend(data.iter().copied()).unwrap();
    w.finish().unwrap();
}

#[test]
fn events_converts_a_video_into_stacks_and_sparse_events() {
    let d = tmp("events");
    // A bright bar sweeping right over a dark background: 30 frames at 1 kHz, 24×12 px.
    let (t, h, w) = (30usize, 12usize, 24usize);
    let mut video = Vec::with_capacity(t * h * w);
    for k in 0..t {
        for _y in 0..h {
            for x in 0..w {
                let edge = 2.0 + 0.6 * k as f32;
                video.push(if (x as f32) < edge { 0.9 } else { 0.1 });
            }
        }
    }
    let video_path = d.join("video.npy");
    write_npy_f32(&video_path, &[t as u64, h as u64, w as u64], &video);
    let out = d.join("stacks.npy");
    let sparse = d.join("events.csv");
    let io =
        ["--video", video_path.to_str().unwrap(), "--out", out.to_str().unwrap(), "--sparse", sparse.to_str().unwrap()];
    let o = evpilot(&[EVENTS_ARGS, &io].concat(), &d);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let bytes = std::fs::read(&out).unwrap();
    let npy = npyz::NpyFile::new(bytes.as_slice()).unwrap();
    assert_eq!(npy.shape(), &[3, 6, 12, 4]);
    let stacks: Vec<u16> = npy.into_vec().unwrap();
    let (on, off): (Vec<_>, Vec<_>) = stacks.chunks(2).enumerate().partition(|(i, _)| i % 2 == 0);
    let on: u64 = on.iter().flat_map(|(_, c)| c.iter()).map(|&c| u64::from(c)).sum();
    let off: u64 = off.iter().flat_map(|(_, c)| c.iter()).map(|&c| u64::from(c)).sum();
    assert!(on > 0 && off == 0, "a brightening sweep gives ON events only ({on} ON, {off} OFF)");
    let csv = std::fs::read_to_string(&sparse).unwrap();
    assert!(csv.starts_with("t_us,x,y,p\n"));
    assert_eq!(csv.lines().count() as u64 - 1, on, "sparse events and stacks count the same events");
    assert!(csv.lines().skip(1).all(|l| l.ends_with(",1")));

    // Bad input: NaN intensities, non-monotonic timestamps, C <= 0, wrong rank.
    let mut nan = video.clone();
    nan[5] = f32::NAN;
    write_npy_f32(&d.join("nan.npy"), &[t as u64, h as u64, w as u64], &nan);
    let o = evpilot(&["events", "--video", "nan.npy", "--fps", "1000", "--out", "x.npy"], &d);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("outside [0, 1]"));
    let times: Vec<f32> = (0..t).map(|k| if k == 7 { 0.001 } else { k as f32 * 0.001 }).collect();
    write_npy_f32(&d.join("times.npy"), &[t as u64], &times);
    let o = evpilot(&["events", "--video", "video.npy", "--timestamps", "times.npy", "--out", "x.npy"], &d);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("increase strictly"));
    let o = evpilot(&["events", "--video", "video.npy", "--fps", "1000", "--contrast", "0", "--out", "x.npy"], &d);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("contrast"));
    let o = evpilot(&["events", "--video", "video.npy", "--fps", "1000", "--contrast-off=-1", "--out", "x.npy"], &d);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("contrast threshold -1"));
    let o = evpilot(&["events", "--video", "video.npy", "--fps", "1000", "--refractory-ms=-2", "--out", "x.npy"], &d);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("refractory"));
    // With a 5 ms refractory period, each pixel's one crossing of the sweep survives (far apart), and
    // stacks and sparse events still agree.
    let io = [
        "--video",
        "video.npy",
        "--out",
        "r.npy",
        "--sparse",
        "r.csv",
        "--refractory-ms",
        "5",
        "--contrast-off",
        "0.3",
    ];
    let o = evpilot(&[EVENTS_ARGS, &io].concat(), &d);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r: Vec<u16> =
        npyz::NpyFile::new(std::fs::read(d.join("r.npy")).unwrap().as_slice()).unwrap().into_vec().unwrap();
    let r_total: u64 = r.iter().map(|&c| u64::from(c)).sum();
    assert_eq!(std::fs::read_to_string(d.join("r.csv")).unwrap().lines().count() as u64 - 1, r_total);
    assert!(r_total > 0 && r_total < on, "the period drops the repeated crossings ({r_total} of {on})");
    // The same video as a folder of 8-bit PNG frames gives the same stacks up to 8-bit rounding
    // (0.9 and 0.1 are not multiples of 1/255): same shape, ON events only.
    std::fs::create_dir_all(d.join("frames")).unwrap();
    for k in 0..t {
        let gray: Vec<u8> = video[k * h * w..(k + 1) * h * w].iter().map(|&v| (v * 255.0).round() as u8).collect();
        let f = std::fs::File::create(d.join(format!("frames/{k:04}.png"))).unwrap();
        let mut enc = png::Encoder::new(std::io::BufWriter::new(f), w as u32, h as u32);
        enc.set_color(png::ColorType::Grayscale);
        enc.set_depth(png::BitDepth::Eight);
        enc.write_header().unwrap().write_image_data(&gray).unwrap();
    }
    let o = evpilot(&[EVENTS_ARGS, &["--video", "frames", "--out", "png_stacks.npy"]].concat(), &d);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let bytes = std::fs::read(d.join("png_stacks.npy")).unwrap();
    let npy = npyz::NpyFile::new(bytes.as_slice()).unwrap();
    assert_eq!(npy.shape(), &[3, 6, 12, 4]);
    let png_stacks: Vec<u16> = npy.into_vec().unwrap();
    let png_on: u64 = png_stacks.chunks(2).step_by(2).flatten().map(|&c| u64::from(c)).sum();
    let png_off: u64 = png_stacks.chunks(2).skip(1).step_by(2).flatten().map(|&c| u64::from(c)).sum();
    assert!(png_on > 0 && png_off == 0);

    write_npy_f32(&d.join("flat.npy"), &[(t * h) as u64, w as u64], &video);
    let o = evpilot(&["events", "--video", "flat.npy", "--fps", "1000", "--out", "x.npy"], &d);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("[T, H, W]"));
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn render_writes_a_frame_and_an_event_image() {
    let d = tmp("render");
    let cfg = workspace().join("configs/quick.toml");
    let o = evpilot(
        &[
            "render",
            "--config",
            cfg.to_str().unwrap(),
            "--test-forest",
            "1",
            "--steps",
            "60",
            "--frames",
            "4",
            "--out",
            "r",
        ],
        &d,
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for name in ["frame.png", "events.png"] {
        let bytes = std::fs::read(d.join("r").join(name)).unwrap();
        assert_eq!(&bytes[1..4], b"PNG", "{name}");
    }
    assert!(String::from_utf8_lossy(&o.stdout).contains("ON"));
    std::fs::remove_dir_all(&d).unwrap();
}

/// The quick preset with a teacher small enough for a test (same code paths).
fn tiny_config(dir: &Path, updates: usize) -> std::path::PathBuf {
    let quick = std::fs::read_to_string(workspace().join("configs/quick.toml")).unwrap();
    let mut table: toml::Table = quick.parse().unwrap();
    table.insert("name".into(), "tiny".into());
    let teacher: toml::Table = toml::from_str(&format!(
        "eval_every = 2\ncheckpoint_every = 1\n[ppo]\nn_envs = 8\nrollout_steps = 16\nupdates = {updates}\n\
             hidden = [8, 8]\nminibatches = 2\nepochs = 1\n"
    ))
    .unwrap();
    table.insert("teacher".into(), teacher.into());
    let dataset: toml::Table = toml::from_str("n_envs = 2\nsteps_per_env = 6\nshard_steps = 3\n").unwrap();
    table.insert("dataset".into(), dataset.into());
    let camera: toml::Table = toml::from_str("width_px = 48\nheight_px = 36\nframes_per_step = 2\nbins = 1\n").unwrap();
    let sim = table.get_mut("sim").and_then(|s| s.as_table_mut()).unwrap();
    sim.insert("camera".into(), camera.into());
    let real: toml::Table =
        toml::from_str("source = \"synthetic\"\n[dataset]\nn_envs = 1\nsteps_per_env = 6\nshard_steps = 3\n").unwrap();
    table.insert("real".into(), real.into());
    let offline: toml::Table = toml::from_str(
        "iterations = 3\nbatch_sequences = 8\nbptt_steps = 2\nburn_in_steps = 1\nholdout_fraction = 0.25\n\
         eval_every = 2\ncheckpoint_every = 1\neval_lanes = 2\n",
    )
    .unwrap();
    table.insert("offline".into(), offline.into());
    let online: toml::Table = toml::from_str(
        "rounds = 2\nn_envs = 2\nrollout_steps = 5\nupdates_per_round = 2\nbatch_size = 4\nalign_batch = 4\n",
    )
    .unwrap();
    table.insert("online".into(), online.into());
    let dagger: toml::Table = toml::from_str("batch_sequences = 8\nbptt_steps = 2\nburn_in_steps = 1\n").unwrap();
    table.insert("dagger".into(), dagger.into());
    let eval: toml::Table = toml::from_str("heldout_forests_per_density = 1\n").unwrap();
    table.insert("eval".into(), eval.into());
    // On these 12×16 event stacks the encoder's last stages run at 1×1, so batches of 8 sequences are
    // the fewest its batch norm takes (`MIN_BATCH_NORM_VALUES`); width 0.25 keeps the test quick.
    let student = table.get_mut("student").and_then(|s| s.as_table_mut()).unwrap();
    student.insert("width_mult".into(), 0.25.into());
    let path = dir.join(format!("tiny{updates}.toml"));
    std::fs::write(&path, toml::to_string(&table).unwrap()).unwrap();
    path
}

/// Panics unless every Markdown table in `md` has as many cells in each row as in its header
/// (escaped `\|` inside a cell does not count).
fn assert_tables_have_full_rows(md: &str) {
    let mut header_cells = None;
    for line in md.lines() {
        if !line.starts_with('|') {
            header_cells = None;
            continue;
        }
        let cells = line.replace("\\|", "").matches('|').count();
        assert_eq!(cells, *header_cells.get_or_insert(cells), "row with other cells than its header: {line}");
    }
}

#[test]
fn the_main_job_writes_a_report_and_skips_finished_stages() {
    let d = tmp("run");
    let cfg = tiny_config(&d, 3);
    let run = || evpilot(&["run", cfg.to_str().unwrap(), "--runs-dir", "runs"], &d);
    let first = run();
    assert!(first.status.success(), "{}", String::from_utf8_lossy(&first.stderr));
    let report = std::fs::read_to_string(d.join("runs/tiny/report.md")).unwrap();
    assert_tables_have_full_rows(&report);
    assert!(report.contains("| PPO state teacher |"), "{report}");
    assert!(report.contains("| scripted hover-and-go (reference"), "{report}");
    assert!(report.contains("| Closest pass, successes (median) [m] |"), "{report}");
    assert!(report.contains("via MSP + simulated FC"), "{report}");
    assert_eq!(report.matches("| 19 | 0.05 |").count(), 9, "per-forest rows for the nine evaluations");
    assert!(report.contains("| BC+DAgger (online rendering) |") && report.contains("| DAgger (online rendering) |"));
    assert!(report.contains("## Policy stage"), "{report}");
    assert!(report.contains("| Approx IL (offline + online through F̂_S, no rendering) |"), "{report}");
    assert!(report.contains("0 frames rendered"), "{report}");
    assert!(report.contains("| BC event student (offline) |"), "{report}");
    assert!(report.contains("Action MSE event–teacher") && report.contains("synthetic shifted-domain"), "{report}");
    for f in ["student.safetensors", "features.safetensors", "log.csv", "curve.svg", "eval/eval.json", "summary.json"] {
        assert!(d.join("runs/tiny/offline").join(f).exists(), "offline/{f}");
    }
    assert!(d.join("runs/tiny/real/manifest.json").exists(), "the stand-in real-world set");
    assert!(report.contains("## Held-out forests (1 per δ)"), "{report}");
    assert!(report.contains("](heldout/success.svg)"), "{report}");
    assert!(d.join("runs/tiny/heldout/success.svg").exists() && d.join("runs/tiny/heldout/success.png").exists());
    let heldout = report.split("## Held-out forests").nth(1).unwrap();
    for row in [
        "| PPO state teacher |",
        "| BC event student (offline) |",
        "| DAgger (online rendering) |",
        "| Approx IL through F̂_S (state-only simulator, no events: what the online stage trains) |",
    ] {
        assert!(heldout.contains(row), "held-out {row}: {heldout}");
    }
    assert!(report.contains("| heldout/online-approx (evaluation on 2 held-out forests) |"), "no rendering: {report}");
    assert_eq!(report.matches("| Approx IL minus |").count(), 2, "comparisons on the test and held-out forests");
    assert!(report.contains("| Success δ=0.04 | Success δ=0.05 | Closest pass δ=0.04 | Closest pass δ=0.05 |"));
    let bc_row = heldout.lines().find(|l| l.starts_with("| BC | ")).unwrap();
    assert_eq!(bc_row.matches(" | ").count(), 4, "BC against approx IL in every column: {bc_row}");
    assert!(bc_row.contains(", p = "), "paired on the same forests: {bc_row}");
    assert_eq!(heldout.matches("| BC+DAgger | ").count(), 1, "{heldout}");
    assert!(d.join("runs/tiny/heldout/online/eval.json").exists() && d.join("runs/tiny/heldout/online/.done").exists());
    assert!(report.contains("## Fixed-point export"), "{report}");
    for f in ["model.evb", "model.onnx", "summary.json"] {
        assert!(d.join("runs/tiny/export").join(f).exists(), "export/{f}");
    }
    assert!(report.contains("| Approx IL student, int8 blob via MSP + simulated FC |"), "{report}");
    assert!(report.contains("| Approx IL student, float via MSP + simulated FC |"), "{report}");
    assert!(d.join("runs/tiny/sil/fixed/eval.json").exists() && d.join("runs/tiny/sil/float/run19.svg").exists());
    for f in ["log.csv", "curve.svg", "teacher.safetensors", "last.safetensors", "eval/eval.json", "eval/run19.svg"] {
        assert!(d.join("runs/tiny/teacher").join(f).exists(), "teacher/{f}");
    }
    let log = std::fs::read_to_string(d.join("runs/tiny/teacher/log.csv")).unwrap();
    assert_eq!(log.lines().count(), 4, "header + one row per update");
    let manifest = std::fs::read_to_string(d.join("runs/tiny/dataset/manifest.json")).unwrap();
    assert_eq!(manifest.matches("\"file\"").count(), 4, "2 envs × 2 shards: {manifest}");
    assert!(report.contains("12 steps in 4 shards"), "{report}");
    let second = run();
    assert!(second.status.success());
    assert_eq!(String::from_utf8_lossy(&second.stderr).matches("skipped").count(), 17, "10 stages, 7 held-out");
    assert_eq!(std::fs::read_to_string(d.join("runs/tiny/report.md")).unwrap(), report, "same numbers on a re-run");
    // The exported blob through the Betaflight SITL protocol, our simulated FC on the other end.
    let sitl = evpilot(&["sil", "--config", cfg.to_str().unwrap(), "--runs-dir", "runs", "--fc", "sitl-sim"], &d);
    let out = String::from_utf8_lossy(&sitl.stdout);
    assert!(sitl.status.success(), "{}", String::from_utf8_lossy(&sitl.stderr));
    assert!(out.contains("int8 blob via the SITL protocol + simulated FC") && out.contains("state packet"), "{out}");
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d.join("runs/tiny/sil-cli/sitl-sim/summary.json")).unwrap())
            .unwrap();
    assert!(summary["state_packets"].as_u64().unwrap() > 20 * 50, "{summary}");
    assert!(out.contains("float via the SITL protocol + simulated FC"), "{out}");
    assert!(d.join("runs/tiny/sil-cli/sitl-sim/fixed/run19.svg").exists());
    assert!(d.join("runs/tiny/sil-cli/sitl-sim/float/eval.json").exists());
    // No SITL listening: a clear error, not a hang.
    let none = evpilot(
        &[
            "sil",
            "--config",
            cfg.to_str().unwrap(),
            "--runs-dir",
            "runs",
            "--fc",
            "betaflight-sitl",
            "--sitl-host",
            "127.0.0.2",
        ],
        &d,
    );
    assert!(!none.status.success() && String::from_utf8_lossy(&none.stderr).contains("is the SITL running"));
    // The paper experiment on top: every table has every row.
    let exp = || evpilot(&["experiment", "paper", "--config", cfg.to_str().unwrap(), "--runs-dir", "runs"], &d);
    let o = exp();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let paper = std::fs::read_to_string(d.join("runs/tiny/experiment/report.md")).unwrap();
    assert_tables_have_full_rows(&paper);
    for row in [
        "| BC | Off. event |",
        "| DAgger | On. event |",
        "| BC+DAgger |",
        "| Approx IL | Off. event + on. state |",
        "| State teacher |",
    ] {
        assert!(paper.contains(row), "Table 1 row {row}: {paper}");
    }
    assert!(paper.contains("## Without quadrotor state") && paper.matches("| Approx IL |").count() >= 1, "{paper}");
    for row in ["| Biases |", "| LastLayer |", "| Decoder |", "| VectorFusion |"] {
        assert!(paper.contains(row), "Table 2 row {row}: {paper}");
    }
    for row in [
        "| w/o state |",
        "| w/o velocities |",
        "| w/o translational velocity |",
        "| w/o angular velocity |",
        "| with state (Full) |",
    ] {
        assert!(paper.contains(row), "Table 3 row {row}: {paper}");
    }
    for row in ["| BC w/o real-world data |", "| BC |", "| Approx IL w/o offline alignment |", "| Approx IL |"] {
        assert!(paper.contains(row), "Table 4 row {row}: {paper}");
    }
    assert!(
        d.join("runs/tiny/experiment/training-time.svg").exists()
            && d.join("runs/tiny/experiment/training-time.png").exists()
    );
    assert!(d.join("runs/tiny-state-none/offline/student.safetensors").exists());
    assert_eq!(paper.matches("| Held-out success δ=0.04 |").count(), 5, "Tables 1-4 and without state: {paper}");
    assert_eq!(paper.matches("| Held-out closest pass δ=0.05 [m] |").count(), 3, "Tables 1-3: {paper}");
    for stage in ["teacher", "offline", "offline-no-real", "online", "online-no-align", "online-biases", "dagger"] {
        assert!(d.join("runs/tiny/heldout").join(stage).join("eval.json").exists(), "heldout/{stage}");
    }
    assert!(d.join("runs/tiny-state-none/heldout/online/eval.json").exists());
    let again = exp();
    assert!(again.status.success());
    assert_eq!(
        std::fs::read_to_string(d.join("runs/tiny/experiment/report.md")).unwrap(),
        paper,
        "same numbers on a re-run"
    );
    // The event student flies given forests with `evpilot eval`, rendering events online.
    let student = d.join("runs/tiny/offline/student.safetensors");
    let o = evpilot(
        &[
            "eval",
            "--policy",
            student.to_str().unwrap(),
            "--config",
            cfg.to_str().unwrap(),
            "--seeds",
            "3,4",
            "--out",
            "se",
        ],
        &d,
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let eval = std::fs::read_to_string(d.join("se/eval.json")).unwrap();
    assert_eq!(eval.matches("\"seed\"").count(), 4, "2 seeds × 2 densities: {eval}");
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn teacher_resumes_exactly_and_eval_flies_given_seeds() {
    let d = tmp("teacher");
    let teacher = |updates: usize, runs: &str, extra: &[&str]| {
        let cfg = tiny_config(&d, updates);
        let mut args = vec!["teacher", "--config", cfg.to_str().unwrap(), "--runs-dir", runs];
        args.extend_from_slice(extra);
        let o = evpilot(&args, &d);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        String::from_utf8_lossy(&o.stderr).into_owned()
    };
    teacher(3, "straight", &[]);
    teacher(2, "resumed", &[]);
    let resumed = teacher(3, "resumed", &["--resume"]);
    assert!(resumed.contains("resuming from") && resumed.contains("update=2"), "{resumed}");
    let eval = |runs: &str| std::fs::read_to_string(d.join(runs).join("tiny/teacher/eval/eval.json")).unwrap();
    assert_eq!(eval("straight"), eval("resumed"), "2 updates + resume to 3 flies like 3 straight updates");
    let log = std::fs::read_to_string(d.join("resumed/tiny/teacher/log.csv")).unwrap();
    assert_eq!(log.lines().count(), 4, "{log}");

    let ckpt = d.join("straight/tiny/teacher/teacher.safetensors");
    let o =
        evpilot(&["eval", "--policy", ckpt.to_str().unwrap(), "--seeds", "3,4", "--density", "0.0", "--out", "ev"], &d);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let json = std::fs::read_to_string(d.join("ev/eval.json")).unwrap();
    assert_eq!(json.matches("\"seed\"").count(), 2, "{json}");
    assert!(d.join("ev/eval.md").exists() && d.join("ev/run01.svg").exists());
    let o = evpilot(&["eval", "--policy", "missing.safetensors"], &d);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("missing.safetensors"));
    std::fs::remove_dir_all(&d).unwrap();
}
