//! openpi's websocket protocol both ways, against openpi's own `openpi-client` package from PyPI
//! (scripts/setup_openpi_client.sh): its `WebsocketClientPolicy` talks to `paravla serve`, and
//! a stand-in for openpi's server (tests/reference/openpi_tools.py, on openpi_client's
//! msgpack_numpy and the websockets package) is evaluated by `paravla eval --policy ws://...`.

use std::collections::HashMap;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

use crate::common;
use common::{ok, paravla, quiet_in_scene, tmp};

const TOOLS: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/tests/reference/openpi_tools.py"
);

/// A child process killed when the test ends.
struct Proc(Child);

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Spawns `cmd` and reads the port from its first stdout line (its last word, after `:` or a
/// space).
fn spawn_listening(mut cmd: Command) -> (Proc, u16) {
    let mut child = cmd
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("spawn");
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let port = line
        .trim()
        .rsplit([':', ' '])
        .next()
        .and_then(|p| p.parse().ok())
        .unwrap_or_else(|| panic!("no port in {line:?}"));
    (Proc(child), port)
}

fn paravla_serve(args: &[&str]) -> (Proc, u16) {
    let mut c = Command::new(env!("CARGO_BIN_EXE_paravla"));
    c.args(["serve", "--port", "0"]).args(args);
    spawn_listening(c)
}

fn standin(actions: &Path, port: u16, extra: &[&str]) -> (Proc, u16) {
    let mut c = Command::new(testkit::openpi_python());
    c.args([TOOLS, "standin-server", "--port", &port.to_string()])
        .args(["--actions", actions.to_str().unwrap()])
        .args(extra);
    spawn_listening(c)
}

fn python(args: &[&str]) -> String {
    let o = Command::new(testkit::openpi_python())
        .arg(TOOLS)
        .args(args)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", testkit::cli::text(&o));
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// A raw little-endian array with its JSON header, as openpi_tools.py reads and writes them.
fn write_raw(path: &Path, dtype: &str, shape: &[usize], bytes: &[u8]) {
    std::fs::write(path, bytes).unwrap();
    std::fs::write(
        path.with_extension("json"),
        serde_json::json!({"dtype": dtype, "shape": shape}).to_string(),
    )
    .unwrap();
}

fn read_raw_f64(path: &Path) -> (Vec<usize>, Vec<f64>) {
    let head = testkit::json(&path.with_extension("json"));
    let shape: Vec<usize> = serde_json::from_value(head["shape"].clone()).unwrap();
    let bytes = std::fs::read(path).unwrap();
    let v = match head["dtype"].as_str().unwrap() {
        "<f8" => bytes
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
            .collect(),
        "<f4" => bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()) as f64)
            .collect(),
        d => panic!("dtype {d}"),
    };
    (shape, v)
}

/// The tiny policy's chunk and executed actions for one observation with `paravla act`
/// (seed 0, step 0).
fn act_chunk(
    ck: &Path,
    d: &Path,
    size: usize,
    av: &[u8],
    wr: &[u8],
    state: &[f64; 8],
) -> (Vec<f64>, Vec<f64>) {
    use safetensors::tensor::TensorView;
    use safetensors::Dtype;
    let s32: Vec<f32> = state.iter().map(|&v| v as f32).collect();
    let sb = bytemuck::cast_slice(&s32).to_vec();
    let views = vec![
        (
            "state",
            TensorView::new(Dtype::F32, vec![1, 8], &sb).unwrap(),
        ),
        (
            "agentview",
            TensorView::new(Dtype::U8, vec![1, size, size, 3], av).unwrap(),
        ),
        (
            "wrist",
            TensorView::new(Dtype::U8, vec![1, size, size, 3], wr).unwrap(),
        ),
    ];
    let meta: HashMap<String, String> = [(
        "instructions".to_string(),
        serde_json::to_string(&["put the bowl on the plate"]).unwrap(),
    )]
    .into();
    let obs = d.join(format!("obs{size}.safetensors"));
    let out = d.join(format!("act{size}.safetensors"));
    safetensors::serialize_to_file(views, Some(meta), &obs).unwrap();
    ok(&paravla(&[
        "act",
        "--policy",
        ck.to_str().unwrap(),
        "--obs",
        obs.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]));
    let bytes = std::fs::read(&out).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let read = |name: &str| -> Vec<f64> {
        bytemuck::pod_collect_to_vec::<u8, f32>(st.tensor(name).unwrap().data())
            .into_iter()
            .map(|v| v as f64)
            .collect()
    };
    (read("chunk"), read("actions"))
}

#[test]
fn openpi_client_gets_the_actions_paravla_act_gives() {
    let d = tmp("serve-openpi-client");
    let ck = common::init_tiny(&d, 5, &[]);
    let (_server, port) = paravla_serve(&["--policy", ck.to_str().unwrap()]);
    // states use the full f64 precision a robot sends; `act` reads f32, so pick f32 values
    let state: [f64; 8] = [0.125, -0.25, 1.0625, 3.0, 0.5, -0.125, 0.03125, -0.03125];
    // 224² (the policy's input) and 160² (resized by the checkpoint's filter on the GPU)
    for size in [224usize, 160] {
        let av: Vec<u8> = (0..size * size * 3).map(|i| (i * 7 % 251) as u8).collect();
        let wr: Vec<u8> = av.iter().map(|v| 255 - v).collect();
        let o = d.join(format!("obs{size}"));
        std::fs::create_dir_all(&o).unwrap();
        write_raw(&o.join("agentview.bin"), "|u1", &[size, size, 3], &av);
        write_raw(&o.join("wrist.bin"), "|u1", &[size, size, 3], &wr);
        let sb: Vec<u8> = state.iter().flat_map(|v| v.to_le_bytes()).collect();
        write_raw(&o.join("state.bin"), "<f8", &[8], &sb);
        std::fs::write(o.join("prompt.txt"), "put the bowl on the plate").unwrap();
        let out = d.join(format!("out{size}"));
        python(&[
            "client-check",
            "--port",
            &port.to_string(),
            "--obs",
            o.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]);
        let meta = testkit::json(&out.join("metadata.json"));
        assert_eq!(meta["server"], "paravla", "{meta}");
        assert_eq!(meta["action_dim"], 7);
        assert_eq!(meta["chunk"], 16, "{meta}");
        assert_eq!(meta["actions"], "chunk");
        assert_eq!(meta["image_size"], 224);
        let keys = meta["observation_keys"].to_string();
        assert!(keys.contains("observation/wrist_image") && keys.contains("prompt"));
        let (shape, got) = read_raw_f64(&out.join("actions.bin"));
        let (want, executed) = act_chunk(&ck, &d, size, &av, &wr, &state);
        assert_eq!(shape, vec![want.len() / 7, 7]);
        // the server sends f64; `act` writes the same values as f32
        let as_f32: Vec<f64> = got.iter().map(|&v| v as f32 as f64).collect();
        assert_eq!(as_f32, want, "size {size}");
        assert_eq!(read_raw_f64(&out.join("actions_fresh.bin")).1, got);
        assert_eq!(read_raw_f64(&out.join("actions_after_error.bin")).1, got);
        let err = std::fs::read_to_string(out.join("error.txt")).unwrap();
        assert!(
            err.contains("Error in inference server") && err.contains("observation/state"),
            "{err}"
        );
        if size == 224 {
            // --ensemble: the executed actions `act` gives, and the metadata says how many
            let (_ens, port) = paravla_serve(&["--policy", ck.to_str().unwrap(), "--ensemble"]);
            let mut c = serve::Connection::open(
                &format!("ws://127.0.0.1:{port}"),
                std::time::Duration::from_secs(60),
            )
            .unwrap();
            let meta = serve::client::to_json(&c.metadata);
            assert_eq!(meta["actions"], "ensembled");
            assert_eq!(meta["execute_steps"], executed.len() / 7, "{meta}");
            use serve::numpy::{str_map, NdArray};
            let req = str_map(vec![
                (
                    "observation/image",
                    NdArray::from_u8(&[size, size, 3], &av).to_value(),
                ),
                (
                    "observation/wrist_image",
                    NdArray::from_u8(&[size, size, 3], &wr).to_value(),
                ),
                (
                    "observation/state",
                    NdArray::from_f64(&[8], &state).to_value(),
                ),
                ("prompt", "put the bowl on the plate".into()),
            ]);
            let got = serve::libero::parse_actions(&c.infer(&req).unwrap()).unwrap();
            let got: Vec<f64> = got.iter().flatten().map(|&v| v as f32 as f64).collect();
            assert_eq!(got, executed);
        }
    }
}

#[test]
fn healthz_answers_and_malformed_requests_name_their_key() {
    use serve::numpy::{str_map, NdArray};
    let (_server, port) = paravla_serve(&["--policy", "noop"]);
    let url = format!("ws://127.0.0.1:{port}");
    // GET /healthz
    let mut s = std::net::TcpStream::connect(("127.0.0.1", port)).unwrap();
    use std::io::{Read, Write};
    s.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        .unwrap();
    let mut r = String::new();
    s.read_to_string(&mut r).unwrap();
    assert!(r.starts_with("HTTP/1.1 200"), "{r}");
    let mut c = serve::Connection::open(&url, std::time::Duration::from_secs(20)).unwrap();
    assert_eq!(
        serve::client::to_json(&c.metadata)["observation_keys"],
        serde_json::json!(["observation/state", "prompt"])
    );
    // controls are acknowledged
    let ack = c
        .infer(&str_map(vec![("__ctrl__", "episode_start".into())]))
        .unwrap();
    assert_eq!(serve::client::to_json(&ack)["__ack__"], "episode_start");
    let obs = |state: NdArray| {
        str_map(vec![
            ("observation/state", state.to_value()),
            ("prompt", "turn on the stove".into()),
        ])
    };
    let reply = c.infer(&obs(NdArray::from_f32(&[8], &[0.0; 8]))).unwrap();
    let actions = serve::libero::parse_actions(&reply).unwrap();
    assert_eq!(actions[0], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]);
    let e = c.infer(&obs(NdArray::from_u8(&[8], &[0; 8]))).unwrap_err();
    assert!(
        e.contains("server error") && e.contains("observation/state"),
        "{e}"
    );
    // a policy that reads ground truth cannot be served
    let o = paravla(&["serve", "--policy", "scripted", "--port", "0"]);
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("cannot be served"),
        "{}",
        testkit::cli::text(&o)
    );
}

/// robosuite's recorded actions for task 6, init 0, fixture episode 0, after the 10 wait steps
/// (their first success is 90 policy steps in; tests/eval_cli.rs replays them in-process).
fn recorded_actions(d: &Path) -> PathBuf {
    let file = d.join("actions.json");
    std::fs::write(
        &file,
        serde_json::to_string(&common::robosuite_task6_actions()).unwrap(),
    )
    .unwrap();
    file
}

#[test]
fn a_served_replay_succeeds_at_the_in_process_step_and_sees_what_openpi_sends() {
    let d = tmp("serve-eval");
    let acts = recorded_actions(&d);
    let rec = d.join("received");
    let (_server, port) = standin(&acts, 0, &["--record", rec.to_str().unwrap()]);
    let out = d.join("r.jsonl");
    let url = format!("ws://127.0.0.1:{port}");
    let o = quiet_in_scene(&[
        "eval",
        "--suite",
        "libero-goal",
        "--task",
        "6",
        "--limit",
        "1",
        "--policy",
        &url,
        "--out",
        out.to_str().unwrap(),
    ])
    .output()
    .unwrap();
    assert!(o.status.success(), "{}", testkit::cli::text(&o));
    let r = testkit::jsonl(&out);
    assert_eq!(r.len(), 1);
    assert_eq!(r[0]["success"], true, "{:?}", r[0]);
    assert_eq!(r[0]["steps"], 90);
    let meta = testkit::json(&PathBuf::from(format!("{}.meta.json", out.display())));
    let identity = meta.to_string();
    assert!(
        identity.contains(&url) && identity.contains("replay stand-in"),
        "{identity}"
    );
    // what the server was sent: openpi's LIBERO keys, dtypes and shapes...
    let keys = testkit::json(&rec.join("keys.json"));
    assert_eq!(keys["observation/image"]["dtype"], "|u1");
    assert_eq!(
        keys["observation/image"]["shape"],
        serde_json::json!([224, 224, 3])
    );
    assert_eq!(
        keys["observation/wrist_image"]["shape"],
        serde_json::json!([224, 224, 3])
    );
    assert_eq!(keys["observation/state"]["dtype"], "<f8");
    assert_eq!(keys["observation/state"]["shape"], serde_json::json!([8]));
    assert_eq!(keys["prompt"]["value"], "put the cream cheese in the bowl");
    // ...and the frames of the first call: the 256² policy view after the 10 wait steps,
    // through openpi_client.image_tools.resize_with_pad, byte for byte
    let mut pngs = Vec::new();
    for cam in ["agentview", "robot0_eye_in_hand"] {
        let png = d.join(format!("{cam}.png"));
        common::first_policy_view("6", cam, 256, &png);
        pngs.push(png);
    }
    let cmp: serde_json::Value = serde_json::from_str(&python(&[
        "compare-frames",
        "--recorded",
        rec.to_str().unwrap(),
        "--agentview",
        pngs[0].to_str().unwrap(),
        "--wrist",
        pngs[1].to_str().unwrap(),
    ]))
    .unwrap();
    for key in ["observation_image", "observation_wrist_image"] {
        assert_eq!(cmp[key]["max_abs_diff"], 0, "{cmp}");
        assert!(
            cmp[key]["max_abs_diff_unrotated"].as_i64().unwrap() > 50,
            "{cmp}"
        );
    }
}

#[test]
fn a_server_killed_mid_run_loses_nothing_and_a_resume_finishes() {
    let d = tmp("serve-kill");
    let acts = d.join("acts.json");
    std::fs::write(&acts, "[]").unwrap(); // the stand-in sends wait actions
                                          // 3 episodes of 20 steps, 4 requests each, one world: the server dies on its 7th request
                                          // (episode 2, mid-way)
    let (server, port) = standin(&acts, 0, &["--die-after", "6"]);
    let out = d.join("r.jsonl");
    let url = format!("ws://127.0.0.1:{port}");
    let eval = || {
        quiet_in_scene(&[
            "eval",
            "--suite",
            "libero-goal",
            "--task",
            "7",
            "--limit",
            "3",
            "--envs",
            "1",
            "--max-steps",
            "20",
            "--policy",
            &url,
            "--connect-timeout",
            "1",
            "--out",
            out.to_str().unwrap(),
        ])
        .output()
        .unwrap()
    };
    let o = eval();
    assert!(!o.status.success(), "{}", testkit::cli::text(&o));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains(&url) && err.contains("resumes"), "{err}");
    let first = testkit::jsonl(&out);
    assert_eq!(first.len(), 2, "{first:?}");
    assert_eq!(first[0]["status"], "ok");
    assert_eq!(first[1]["status"], "error");
    drop(server);
    let (_server, _) = standin(&acts, port, &[]);
    let o = eval();
    assert!(o.status.success(), "{}", testkit::cli::text(&o));
    let all = testkit::jsonl(&out);
    let ok_keys: Vec<&str> = all
        .iter()
        .filter(|r| r["status"] == "ok")
        .map(|r| r["episode_key"].as_str().unwrap())
        .collect();
    assert_eq!(ok_keys.len(), 3, "{all:?}");
    let mut unique = ok_keys.clone();
    unique.sort();
    unique.dedup();
    assert_eq!(unique.len(), 3, "{all:?}");
    assert!(all
        .iter()
        .all(|r| r["steps"] == 20 || r["status"] == "error"));
}

#[test]
fn bench_serve_prints_both_paths() {
    let o = ok(&paravla(&[
        "bench",
        "serve",
        "--policy",
        "noop",
        "--calls",
        "5",
        "--clients",
        "3",
        "--json",
    ]));
    let v: serde_json::Value = serde_json::from_str(o.trim()).unwrap();
    for k in [
        "in_process_ms",
        "round_trip_ms",
        "concurrent_rps",
        "in_process_batch_rps",
    ] {
        assert!(v[k].as_f64().unwrap() > 0.0, "{v}");
    }
    assert!(v["mean_server_batch"].as_f64().unwrap() >= 1.0, "{v}");
}

#[test]
fn batched_requests_of_several_connections_get_their_own_answers() {
    use serve::numpy::{str_map, NdArray};
    let d = tmp("serve-batch");
    let ck = common::init_tiny(&d, 7, &["--image-size", "56"]);
    let req = |k: usize| {
        let img: Vec<u8> = (0..56 * 56 * 3)
            .map(|i| ((i * (7 + k)) % 251) as u8)
            .collect();
        str_map(vec![
            (
                "observation/image",
                NdArray::from_u8(&[56, 56, 3], &img).to_value(),
            ),
            (
                "observation/wrist_image",
                NdArray::from_u8(&[56, 56, 3], &img).to_value(),
            ),
            (
                "observation/state",
                NdArray::from_f64(&[8], &[0.1 * k as f64; 8]).to_value(),
            ),
            (
                "prompt",
                [
                    "put the bowl on the plate",
                    "turn on the stove",
                    "open the top drawer",
                ][k]
                    .into(),
            ),
        ])
    };
    let infer_on = |port: u16, k: usize| {
        let mut c = serve::Connection::open(
            &format!("ws://127.0.0.1:{port}"),
            std::time::Duration::from_secs(120),
        )
        .unwrap();
        serve::libero::parse_actions(&c.infer(&req(k)).unwrap()).unwrap()
    };
    // one at a time
    let (_single, p1) = paravla_serve(&["--policy", ck.to_str().unwrap(), "--max-batch", "1"]);
    let alone: Vec<_> = (0..3).map(|k| infer_on(p1, k)).collect();
    // three connections at once, batched
    let (_batched, p2) =
        paravla_serve(&["--policy", ck.to_str().unwrap(), "--batch-wait-ms", "3000"]);
    // all three connected before any asks, so the server waits for all three
    let conns: Vec<serve::Connection> = (0..3)
        .map(|_| {
            serve::Connection::open(
                &format!("ws://127.0.0.1:{p2}"),
                std::time::Duration::from_secs(120),
            )
            .unwrap()
        })
        .collect();
    let t0 = std::time::Instant::now();
    let together: Vec<_> = std::thread::scope(|s| {
        let h: Vec<_> = conns
            .into_iter()
            .enumerate()
            .map(|(k, mut c)| {
                let r = req(k);
                s.spawn(move || serve::libero::parse_actions(&c.infer(&r).unwrap()).unwrap())
            })
            .collect();
        h.into_iter().map(|h| h.join().unwrap()).collect()
    });
    // answered as one batch: well before the 20 s the first request would otherwise wait
    assert!(t0.elapsed().as_secs_f64() < 10.0, "{:?}", t0.elapsed());
    for k in 0..3 {
        let (a, b) = (&alone[k], &together[k]);
        let err = a
            .iter()
            .flatten()
            .zip(b.iter().flatten())
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f64::max);
        assert!(err < 1e-4, "request {k}: batched differs by {err}");
    }
    // and the three answers differ from each other (the routing is checked, not only equality)
    assert_ne!(alone[0], alone[1]);
    assert_ne!(alone[1], alone[2]);
}
