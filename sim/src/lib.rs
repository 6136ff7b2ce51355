//! LIBERO-Goal simulator on MuJoCo 3.17 (scene, OSC controller, cameras, predicates, batched worlds). Not built yet: see the simulator issue.
