//! Batched worlds are independent and deterministic: 1 or 8 threads, and a world inside a batch
//! or alone, give bit-identical trajectories.

use crate::common;

use sim::{Batch, World};

fn actions(steps: usize, envs: usize) -> Vec<Vec<[f64; 7]>> {
    let mut x: u32 = 12345;
    let mut next = || {
        x = x.wrapping_mul(1103515245).wrapping_add(12345);
        (x >> 8) as f64 / (1 << 24) as f64 * 2.0 - 1.0
    };
    (0..steps)
        .map(|_| (0..envs).map(|_| std::array::from_fn(|_| next())).collect())
        .collect()
}

#[test]
fn batches_are_bit_identical_across_thread_counts_and_sizes() {
    let scene = common::load_scene();
    let task = &scene.tasks[6];
    let (envs, steps) = (8, 12);
    let acts = actions(steps, envs);
    let run = |threads: usize| -> Vec<Vec<[f64; 79]>> {
        let mut b = Batch::new(&scene, task, envs, threads).unwrap();
        for i in 0..envs {
            b.reset(i, &scene, task, &task.init_states[i], &scene.fixtures[i])
                .unwrap();
        }
        acts.iter()
            .map(|a| {
                b.step(a);
                b.worlds().iter().map(|w| w.state()).collect()
            })
            .collect()
    };
    let one = run(1);
    let eight = run(8);
    assert_eq!(one, eight, "1 thread vs 8 threads");

    // world 5 alone follows the same trajectory as inside the batch
    let mut w = World::new(&scene, task).unwrap();
    w.reset(&scene, task, &task.init_states[5], &scene.fixtures[5])
        .unwrap();
    for (t, a) in acts.iter().enumerate() {
        w.step(&a[5]);
        assert_eq!(w.state(), one[t][5], "step {t}");
    }
    // and the worlds really moved and differ from each other
    assert_ne!(one[steps - 1][0], one[steps - 1][1]);
    assert_ne!(one[0][0], one[steps - 1][0]);
}
