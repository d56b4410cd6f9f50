//! Cross-crate checks: the simulator obeys `evpilot-core`'s action-scaling contract, and flights on
//! the paper's test forests are reproducible byte for byte.

use evpilot_core::{ActionScaling, CtbrCommand};
use evpilot_sim::controller::HoverAndGo;
use evpilot_sim::forest::Forest;
use evpilot_sim::{Env, EnvModel, Scenario, SimConfig, testset};

#[test]
fn core_hover_action_holds_the_quadrotor_still_in_the_simulator() {
    let model = EnvModel::new(SimConfig::default()).unwrap();
    let q = &model.cfg.quad;
    let scaling = ActionScaling::for_platform(
        q.mass_kg as f32,
        (4.0 * model.quad.thrust_max_n()) as f32,
        q.rate_max_rad_s.map(|r| r as f32),
    );
    assert_eq!(scaling, model.quad.scaling);
    let hover = scaling.action(&CtbrCommand { thrust_mps2: 9.81, rate_rad_s: [0.0; 3] }).unwrap();
    let forest = Forest::from_trees(&model.cfg.world, Vec::new());
    let start = model.start_position();
    let mut env = Env::new(model, Scenario { forest, start_pos_world_m: start, command_world_mps: [1.0, 0.0, 0.0] });
    for _ in 0..250 {
        assert!(env.step(hover).unwrap().done.is_none());
    }
    let p = env.quad().pos_world_m;
    // f32 rounding of the thrust action leaves a residual acceleration of order 1e-6 m/s².
    assert!((p.x - start[0]).abs() < 1e-6 && (p.y - start[1]).abs() < 1e-6, "{p:?}");
    assert!((p.z - start[2]).abs() < 1e-3, "{p:?}");
}

#[test]
fn test_forest_flights_are_reproducible() {
    let model = EnvModel::new(SimConfig::default()).unwrap();
    let forests = testset::test_forests();
    let ctl = HoverAndGo::default();
    let fly = |k: usize| {
        let mut env = Env::new(model.clone(), testset::scenario(&model, &forests[k]));
        (env.fly(&mut ctl.clone()).unwrap(), env.state().stats)
    };
    for k in [0, 13] {
        let (a, sa) = fly(k);
        let (b, sb) = fly(k);
        assert_eq!(a, b);
        assert_eq!(sa, sb);
        assert!(sa.done.is_some());
    }
}
