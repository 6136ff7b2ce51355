//! Sampled episode starts (`sim::sample`): LIBERO's placement of each task's BDDL `:init`,
//! checked with the simulator's own predicates and contacts, and the checks themselves shown
//! to reject bad starts.

use crate::common;

use sim::sample::{self, SampleConfig};
use sim::tasks::{Predicate, NQ};
use sim::World;

#[test]
fn sampled_starts_satisfy_init_rest_and_stay_in_their_regions() {
    let scene = common::load_scene();
    let cfg = SampleConfig {
        seed: 4,
        count: 5,
        ..Default::default()
    };
    for task in &scene.tasks {
        let (starts, _) = sample::sample_starts(&scene, task, &cfg).unwrap();
        assert_eq!(starts.len(), 5);
        let mut w = World::new(&scene, task).unwrap();
        let init = sample::init_conditions(&w, task).unwrap();
        for s in &starts {
            let c =
                sample::check(&scene, task, &mut w, &init, &s.state, &s.fixture_poses, 10).unwrap();
            assert!(
                c.accepted(&cfg).is_none(),
                "task {} start {}: {c:?}",
                task.id,
                s.index
            );
            // none of the official states, and no two starts alike
            assert!(task
                .init_states
                .iter()
                .all(|o| o[1..1 + NQ] != s.state[1..1 + NQ]));
            // every object and fixture placed on the table lies in its BDDL range
            for p in &task.init {
                let Predicate::On { a, b } = p else { continue };
                let r = &task.regions[b];
                if r.target != "main_table" {
                    continue;
                }
                let [x0, y0, x1, y1] = r.ranges[0];
                let o = &task.objects[a];
                let (x, y) = if o.is_fixture {
                    let p = s.fixture_poses[&o.root_body].pos;
                    (p[0], p[1])
                } else {
                    w.reset(&scene, task, &s.state, &s.fixture_poses).unwrap();
                    let p = w.position(&o.root_body).unwrap();
                    (p[0], p[1])
                };
                assert!(
                    (x0..=x1).contains(&x) && (y0..=y1).contains(&y),
                    "task {} {a} at ({x}, {y}) outside {b} {:?}",
                    task.id,
                    r.ranges[0]
                );
            }
        }
        assert_ne!(starts[0].state, starts[1].state);
        // seeded: the same seed gives the same starts, another seed others
        let (again, _) = sample::sample_starts(&scene, task, &cfg).unwrap();
        assert_eq!(again[3].state, starts[3].state);
        let other = SampleConfig {
            seed: 5,
            ..cfg.clone()
        };
        let (o, _) = sample::sample_starts(&scene, task, &other).unwrap();
        assert_ne!(o[0].state, starts[0].state);
    }
}

#[test]
fn the_checks_reject_what_they_should() {
    let scene = common::load_scene();
    // task 8: put the bowl on the plate
    let task = &scene.tasks[8];
    let mut w = World::new(&scene, task).unwrap();
    let init = sample::init_conditions(&w, task).unwrap();
    let cfg = SampleConfig::default();
    let (starts, _) = sample::sample_starts(
        &scene,
        task,
        &SampleConfig {
            count: 1,
            ..Default::default()
        },
    )
    .unwrap();
    let good = &starts[0];
    // free joints' qpos addresses (task.json qpos_layout): the bowl at 9, the plate at 30
    let (b, p) = (1 + 9, 1 + 30);
    // the bowl dropped into the plate, 2 cm low: interpenetration (and no longer on its region)
    let mut bad = good.state;
    bad[b] = bad[p];
    bad[b + 1] = bad[p + 1];
    bad[b + 2] -= 0.02;
    let c = sample::check(&scene, task, &mut w, &init, &bad, &good.fixture_poses, 10).unwrap();
    assert!(c.penetration > cfg.max_penetration, "{c:?}");
    assert!(!c.init_holds, "{c:?}");
    // the bowl 20 cm up in the air: above its region's box (:init fails) and still falling
    // after 3 wait steps
    let mut high = good.state;
    high[b + 2] += 0.2;
    let c = sample::check(&scene, task, &mut w, &init, &high, &good.fixture_poses, 3).unwrap();
    assert!(!c.init_holds && c.speed > cfg.rest_speed, "{c:?}");
    // the official states: objects spread ±1.5 cm (±2 cm the cheese) about their regions'
    // centres while the BDDL boxes are ±1 cm, so :init holds in few of them
    let held = (0..50)
        .filter(|&i| {
            sample::check(
                &scene,
                task,
                &mut w,
                &init,
                &task.init_states[i],
                &scene.fixtures[i],
                0,
            )
            .unwrap()
            .init_holds
        })
        .count();
    assert!(held < 10, "{held}");
}
