//! Renderer: projected tree width, ground and sky, determinism.

use super::camera::Camera;
use super::scene::{Hit, Scene};
use super::*;
use crate::config::WorldConfig;
use crate::dynamics::QuadState;
use crate::forest::{Forest, Tree};
use crate::math::{Quat, Vec3};

fn pose(x: f64, y: f64, z: f64, yaw: f64) -> QuadState<f64> {
    QuadState { pos_world_m: Vec3::new(x, y, z), att_world_body: Quat::from_yaw(yaw), ..QuadState::default() }
}

#[test]
fn a_tree_at_known_distance_has_its_projected_width() {
    let world = WorldConfig::default();
    // A camera mounted 0.3 m ahead of the centre of mass sees a tree 0.3 m farther off the same.
    for (dist, r, ahead) in [(5.0, 0.4, 0.0), (10.0, 0.3, 0.0), (20.0, 0.5, 0.0), (5.0, 0.4, 0.3)] {
        let tree = Tree { x_m: 50.0 + ahead + dist, y_m: 50.0, radius_m: r };
        let scene = Scene::new(&Forest::from_trees(&world, vec![tree]), 2.0, 150.0, 1);
        let cam = Camera::new(640, 480, 90.0, 0.0, [ahead, 0.0, 0.0]);
        let mut img = vec![0.0f32; cam.width * cam.height];
        let mut depth = vec![0.0f32; cam.width * cam.height];
        render(&cam, &scene, &pose(50.0, 50.0, 2.0, 0.0), &mut img, Some(&mut depth));
        // Middle row: the pixels whose depth is the tree's (not ground, not sky).
        let row = &depth[(cam.height / 2) * cam.width..][..cam.width];
        let width_px = row.iter().filter(|&&d| d.is_finite() && (d as f64) < dist + r + 1e-6).count() as f64;
        // Silhouette half-angle asin(r/d) → projected width 2 f tan(asin(r/d)).
        let expect = 2.0 * cam.focal_px * (r / dist).asin().tan();
        assert!((width_px - expect).abs() <= 2.0, "d {dist} r {r}: {width_px} px vs {expect:.1}");
        let centre = row[cam.width / 2] as f64;
        assert!((centre - (dist - r)).abs() < 1e-3, "depth at the centre {centre}");
    }
}

#[test]
fn ground_below_and_sky_above_and_textures_vary() {
    let world = WorldConfig::default();
    let scene = Scene::new(&Forest::from_trees(&world, vec![]), 2.0, 150.0, 3);
    let o = [50.0, 50.0, 2.0];
    assert!(matches!(scene.cast(o, [0.6, 0.0, -0.8]), Hit::Ground { t } if (t - 2.5).abs() < 1e-12));
    assert_eq!(scene.cast(o, [0.6, 0.0, 0.8]), Hit::Sky);
    let cam = Camera::new(64, 48, 90.0, 0.0, [0.0; 3]);
    let mut img = vec![0.0f32; 64 * 48];
    let frames = super::frames_rendered();
    render(&cam, &scene, &pose(50.0, 50.0, 2.0, 0.3), &mut img, None);
    assert!(super::frames_rendered() > frames, "the frame counter counts");
    let (top, bottom) = (&img[..64 * 20], &img[64 * 28..]);
    let mean = |s: &[f32]| s.iter().sum::<f32>() / s.len() as f32;
    assert!(mean(top) > mean(bottom), "sky brighter than ground");
    let distinct = |s: &[f32]| {
        let mut v: Vec<u32> = s.iter().map(|x| (x * 1000.0) as u32).collect();
        v.sort_unstable();
        v.dedup();
        v.len()
    };
    assert!(distinct(bottom) > 50 && distinct(top) > 20, "textured, not flat");
}

#[test]
fn grid_traversal_finds_the_nearest_tree_like_brute_force() {
    use rand::{Rng, SeedableRng};
    let world = WorldConfig::default();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let forest = Forest::generate(&world, 0.08, [50.0, 50.0], &mut rng);
    let scene = Scene::new(&forest, 2.0, 150.0, 1);
    for _ in 0..3000 {
        let o = [rng.random_range(0.0..100.0), rng.random_range(0.0..100.0), rng.random_range(0.5..5.0)];
        let a: f64 = rng.random_range(-3.2..3.2);
        let e: f64 = rng.random_range(-0.3..0.3);
        let d = [a.cos() * e.cos(), a.sin() * e.cos(), e.sin()];
        let brute =
            forest.trees().iter().filter_map(|t| super::scene::circle_hit(o, d, t)).fold(f64::INFINITY, f64::min);
        let t_ground = if d[2] < 0.0 { -o[2] / d[2] } else { f64::INFINITY };
        let t_top = if d[2] > 0.0 { (world.ceiling_m - o[2]) / d[2] } else { f64::INFINITY };
        // A tree hit counts only below the tree tops.
        let brute = if brute < t_top { brute } else { f64::INFINITY };
        let expect = brute.min(t_ground);
        let got = scene.cast(o, d).distance_m();
        let expect = if expect <= 150.0 { expect } else { f64::INFINITY };
        assert!(got == expect || (got - expect).abs() < 1e-9, "{o:?} {d:?}: {got} vs {expect}");
    }
}

#[test]
fn azimuth_fan_finds_the_same_hits_as_the_grid_traversal() {
    use rand::{Rng, SeedableRng};
    let world = WorldConfig::default();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let (mut trees, mut in_overflowing_bins) = (0, 0);
    // Sparse and dense forests, and rows of thin poles behind each other (silhouettes narrower
    // than a bin, so none hides the next: looking along a row, the bins overflow into the grid
    // fallback).
    let poles: Vec<Tree> = (0..400)
        .map(|k| Tree { x_m: 5.0 + 0.25 * f64::from(k % 100), y_m: 12.5 * f64::from(k / 100 + 1), radius_m: 0.001 })
        .collect();
    let forests = [
        Forest::generate(&world, 0.02, [50.0, 50.0], &mut rng),
        Forest::generate(&world, 0.3, [50.0, 50.0], &mut rng),
        Forest::from_trees(&world, poles),
    ];
    for (f, forest) in forests.iter().enumerate() {
        let scene = Scene::new(forest, 4.0, 150.0, 1);
        for j in 0..40 {
            let o = if f == 2 {
                [rng.random_range(0.0..4.0), 12.5 * f64::from(j % 4 + 1) + rng.random_range(-1e-4..1e-4), 2.0]
            } else {
                [rng.random_range(-5.0..105.0), rng.random_range(-5.0..105.0), rng.random_range(0.2..6.0)]
            };
            let fan = super::fan::AzimuthFan::new(&scene, o);
            for i in 0..2000 {
                // Along the poles' row; else every tenth ray exactly along an axis or a diagonal
                // (bin and quadrant edges), the rest anywhere.
                let a: f64 = if f == 2 {
                    rng.random_range(-2e-3..2e-3)
                } else if i % 10 == 0 {
                    f64::from(i / 10 % 8) * core::f64::consts::FRAC_PI_4
                } else {
                    rng.random_range(-3.2..3.2)
                };
                let e: f64 = rng.random_range(-1.5..1.5);
                let d = [a.cos() * e.cos(), a.sin() * e.cos(), e.sin()];
                let (got, want) = (fan.cast(&scene, o, d), scene.cast(o, d));
                assert_eq!(got, want, "{o:?} {d:?}");
                trees += usize::from(matches!(want, Hit::Tree { .. }));
                in_overflowing_bins += usize::from(fan.overflows_at(d));
            }
        }
    }
    assert!(trees > 50_000, "the rays hit trees ({trees})");
    assert!(in_overflowing_bins > 1000, "rays in overflowing bins ({in_overflowing_bins})");
}

#[test]
fn rows_in_lanes_are_bit_for_bit_the_per_pixel_rays_and_texels() {
    use super::camera::RayRow;
    use super::texture::{Texel, TexelRow};
    let cam = Camera::new(203, 7, 100.0, 15.0, [0.1, 0.0, 0.05]);
    let (_, rot) = cam
        .pose(&QuadState { att_world_body: Quat::new(0.9, 0.2, -0.3, 0.1).normalized(), ..pose(1.0, 2.0, 3.0, 0.0) });
    let mut rays = RayRow::new(cam.width);
    let mut texels = TexelRow::new(cam.width);
    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(4);
    for v in 0..cam.height {
        rays.fill(&cam, &rot, v, 0..cam.width);
        let mut want = Vec::new();
        for u in 0..cam.width {
            assert_eq!([rays.x[u], rays.y[u], rays.z[u]], cam.ray_world(&rot, u, v));
            // Coordinates across lattice cells of both signs, large ones included.
            let t = Texel {
                u: rand::Rng::random_range(&mut rng, -300.0..300.0),
                v: rand::Rng::random_range(&mut rng, -3.0..3.0),
                seed: rand::Rng::random(&mut rng),
                offset: rand::Rng::random_range(&mut rng, -0.2..0.8),
                gain: rand::Rng::random_range(&mut rng, 0.0..0.9),
            };
            texels.set(u, t);
            want.push(t.intensity());
        }
        let mut got = vec![0.0f32; cam.width];
        texels.shade(&mut got);
        assert_eq!(
            got.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
            want.iter().map(|x| x.to_bits()).collect::<Vec<_>>()
        );
        assert!(want.iter().all(|x| (0.0..=1.0).contains(x)));
    }
}

#[test]
fn a_frame_is_bit_for_bit_the_per_pixel_reference_on_the_grid_traversal() {
    use rand::{Rng, SeedableRng};
    let world = WorldConfig::default();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(21);
    // A forest, plus a row of thin poles along x at y = 30 m that the last poses look down (so
    // that pixels go through the fan's overflow fallback too).
    let mut trees = Forest::generate(&world, 0.12, [50.0, 50.0], &mut rng).trees().to_vec();
    trees.extend((0..100).map(|k| Tree { x_m: 40.0 + 0.25 * f64::from(k), y_m: 30.0, radius_m: 1e-5 }));
    let mut scene = Scene::new(&Forest::from_trees(&world, trees), 4.0, 150.0, 0x1234_5678_9ABC);
    scene.texture_scale = 1.3;
    let mut tree_pixels = 0;
    for k in 0..14 {
        // An odd width for the last poses, so that the centre column looks exactly down the poles.
        let cam = Camera::new(96 + usize::from(k >= 12), 72, 110.0, 20.0, [0.08, 0.01, 0.03]);
        let (mut img, mut depth) = (vec![0.0f32; cam.width * 72], vec![0.0f32; cam.width * 72]);
        let q = if k < 12 {
            // Any attitude, looking straight up or down included.
            let mut q =
                pose(rng.random_range(0.0..100.0), rng.random_range(0.0..100.0), rng.random_range(0.3..8.0), 0.0);
            q.att_world_body =
                Quat::new(rng.random(), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random())
                    .normalized();
            q
        } else {
            pose(39.0, 30.0 - 0.01 + 1e-4 * f64::from(k - 12), 2.0, 0.0)
        };
        render(&cam, &scene, &q, &mut img, Some(&mut depth));
        let (mut want, mut want_depth) = (vec![0.0f32; img.len()], vec![0.0f32; img.len()]);
        render_per_pixel(&cam, &scene, &q, &mut want, Some(&mut want_depth));
        let (o, rot) = cam.pose(&q);
        for (i, (&got, &want)) in img.iter().zip(&want).enumerate() {
            assert_eq!(got.to_bits(), want.to_bits(), "pixel {i} of {q:?}");
            assert_eq!(depth[i].to_bits(), want_depth[i].to_bits(), "depth {i} of {q:?}");
        }
        for v in 0..cam.height {
            for u in 0..cam.width {
                let hit = scene.cast(o, cam.ray_world(&rot, u, v));
                tree_pixels += usize::from(matches!(hit, Hit::Tree { .. }));
            }
        }
        if k >= 12 {
            let fan = super::fan::AzimuthFan::new(&scene, o);
            let overflowing = (0..cam.height * cam.width)
                .filter(|i| fan.overflows_at(cam.ray_world(&rot, i % cam.width, i / cam.width)))
                .count();
            assert!(overflowing > 50, "pixels looking down the row of poles overflow their bins ({overflowing})");
        }
    }
    assert!(tree_pixels > 10_000, "trees in view ({tree_pixels} pixels)");
}

#[test]
fn same_pose_same_bytes_whatever_the_thread_count() {
    let world = WorldConfig::default();
    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(2);
    let forest = Forest::generate(&world, 0.05, [2.0, 50.0], &mut rng);
    let scene = Scene::new(&forest, 2.0, 150.0, 9);
    let cam = Camera::new(160, 120, 90.0, 10.0, [0.05, 0.0, 0.02]);
    let frame = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| {
            let mut img = vec![0.0f32; 160 * 120];
            let mut q = pose(2.0, 50.0, 2.0, 0.1);
            q.att_world_body = Quat::new(0.99, 0.05, -0.08, 0.05).normalized();
            render(&cam, &scene, &q, &mut img, None);
            img.iter().flat_map(|v| v.to_le_bytes()).collect::<Vec<u8>>()
        })
    };
    assert_eq!(frame(1), frame(2));
}

#[test]
fn poses_in_a_step_follow_the_substeps() {
    let a = pose(0.0, 0.0, 2.0, 0.0);
    let subs: Vec<QuadState<f64>> = (1..=8).map(|i| pose(0.1 * i as f64, 0.0, 2.0, 0.0)).collect();
    let poses = poses_in_step(&a, &subs, 16);
    assert_eq!(poses.len(), 16);
    for (j, p) in poses.iter().enumerate() {
        assert!((p.pos_world_m.x - 0.05 * (j + 1) as f64).abs() < 1e-12, "{j}: {}", p.pos_world_m.x);
    }
    assert_eq!(poses_in_step(&a, &subs, 8)[3], subs[3]);
}

#[test]
fn three_band_map_of_a_tree_ahead_matches_the_teacher_map() {
    use super::distance_bands::{bins_per_band, three_band_distance_map};
    let world = WorldConfig::default();
    let (dist, r) = (8.0, 0.4);
    let forest = Forest::from_trees(&world, vec![Tree { x_m: 50.0 + dist, y_m: 50.0, radius_m: r }]);
    let scene = Scene::new(&forest, 4.0, 150.0, 1);
    let cam = Camera::dvxplorer();
    let mut img = vec![0.0f32; cam.width * cam.height];
    let mut depth = vec![0.0f32; cam.width * cam.height];
    let q = pose(50.0, 50.0, 5.0, 0.0);
    render(&cam, &scene, &q, &mut img, Some(&mut depth));
    let n = bins_per_band(&cam, 11.25);
    assert_eq!(n, 8, "90° / 11.25°");
    let mut bands = vec![0.0f32; 3 * n];
    three_band_distance_map(&cam, &depth, 11.25, 20.0, &mut bands).unwrap();
    assert!(three_band_distance_map(&cam, &depth[1..], 11.25, 20.0, &mut bands).is_err());
    // The tree straddles the optical axis: the two centre bins of every band see its surface (the
    // nearest point, d − r, lies on the middle row; the top and bottom bands see it slightly further).
    for band in 0..3 {
        for k in [3, 4] {
            let v = f64::from(bands[band * n + k]);
            assert!(v >= dist - r - 1e-3 && v < dist - r + 0.6, "band {band} bin {k}: {v}");
        }
    }
    assert!((f64::from(bands[n + 3]) - (dist - r)).abs() < 0.01);
    // Away from the tree: sky above (range cap), ground below (closer than the cap).
    assert_eq!(bands[0], 20.0);
    assert!(bands[2 * n] < 20.0, "the bottom band sees the ground");
    // The teacher's map agrees on the tree: its centre bins read d − r.
    let mut teacher = vec![0.0; 10];
    crate::distance_map::scan(&forest, &crate::config::SensorConfig::default(), 50.0, 50.0, 0.0, &mut teacher).unwrap();
    assert!((teacher[4] - (dist - r)).abs() < 1e-9 && (teacher[5] - (dist - r)).abs() < 1e-9);
}

#[test]
fn integral_floats_convert_to_the_same_integers_as_a_cast() {
    let limit = 1 << 22;
    for x in (-limit + 1..limit).step_by(997).chain([-limit + 1, -1, 0, 1, limit - 1]) {
        assert_eq!(super::integral_f32_to_i32(x as f32), x);
    }
}
