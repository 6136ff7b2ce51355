//! The observation format of openpi's LIBERO client (`examples/libero/main.py`; docs/serve.md):
//!
//! ```text
//! observation/image        |u1 (224, 224, 3)  agentview, the 256² render rotated 180°, then
//!                                               resize-with-pad to 224 (PIL bilinear)
//! observation/wrist_image  |u1 (224, 224, 3)  eye-in-hand, the same way
//! observation/state        <f8 (8,)           eef position, axis-angle, two gripper joints
//! prompt                   str                the episode's instruction
//! reply: actions           float (H, 7)       the client executes the first replan_steps (5)
//! ```

use policy::{Frames, Observation};
use rmpv::Value;

use crate::numpy::{get, str_map, NdArray};

pub const IMAGE: &str = "observation/image";
pub const WRIST_IMAGE: &str = "observation/wrist_image";
pub const STATE: &str = "observation/state";
pub const PROMPT: &str = "prompt";
/// openpi's LIBERO example renders at 256² (`LIBERO_ENV_RESOLUTION`) and sends 224².
pub const RENDER_SIZE: usize = 256;
pub const SEND_SIZE: usize = 224;
/// Actions of each chunk the LIBERO client executes before asking again.
pub const REPLAN_STEPS: usize = 5;

/// PIL's fixed-point precision for 8-bit resampling (Pillow `libImaging/Resample.c`).
const PRECISION_BITS: u32 = 32 - 8 - 2;

/// PIL's bilinear ("triangle", support 1) coefficients for one axis, as `(first input index,
/// fixed-point weights)` per output index: support scaled by max(in/out, 1), centre
/// `(o + 0.5)·in/out`, weights normalised, then rounded to 22 fractional bits.
fn pil_bilinear_taps(input: usize, output: usize) -> Vec<(usize, Vec<i32>)> {
    let scale = input as f64 / output as f64;
    let filterscale = scale.max(1.0);
    let support = filterscale; // bilinear support 1.0
    (0..output)
        .map(|o| {
            let centre = (o as f64 + 0.5) * scale;
            let xmin = ((centre - support + 0.5) as i64).max(0) as usize; // C's (int) truncates
            let xmax = ((centre + support + 0.5) as i64).min(input as i64) as usize;
            let w: Vec<f64> = (xmin..xmax)
                .map(|x| {
                    let t = ((x as f64 - centre + 0.5) / filterscale).abs();
                    if t < 1.0 {
                        1.0 - t
                    } else {
                        0.0
                    }
                })
                .collect();
            let total: f64 = w.iter().sum();
            let fixed = w
                .iter()
                .map(|&k| {
                    let k = if total != 0.0 { k / total } else { k };
                    let s = k * (1u32 << PRECISION_BITS) as f64;
                    if s < 0.0 {
                        (s - 0.5) as i32
                    } else {
                        (s + 0.5) as i32
                    }
                })
                .collect();
            (xmin, fixed)
        })
        .collect()
}

fn clip8(v: i64) -> u8 {
    (v >> PRECISION_BITS).clamp(0, 255) as u8
}

/// `Image.resize((w, h), Image.BILINEAR)` on an RGB8 image, bit-exact to Pillow: a horizontal
/// pass rounded to 8 bits, then a vertical pass (each skipped when that side is unchanged).
pub fn pil_resize_bilinear(rgb: &[u8], h: usize, w: usize, out_h: usize, out_w: usize) -> Vec<u8> {
    assert_eq!(rgb.len(), h * w * 3);
    let half = 1i64 << (PRECISION_BITS - 1);
    let horizontal = if out_w != w {
        let taps = pil_bilinear_taps(w, out_w);
        let mut out = vec![0u8; h * out_w * 3];
        for y in 0..h {
            for (x, (x0, k)) in taps.iter().enumerate() {
                for c in 0..3 {
                    let mut s = half;
                    for (j, &kj) in k.iter().enumerate() {
                        s += rgb[(y * w + x0 + j) * 3 + c] as i64 * kj as i64;
                    }
                    out[(y * out_w + x) * 3 + c] = clip8(s);
                }
            }
        }
        out
    } else {
        rgb.to_vec()
    };
    if out_h == h {
        return horizontal;
    }
    let taps = pil_bilinear_taps(h, out_h);
    let mut out = vec![0u8; out_h * out_w * 3];
    for (y, (y0, k)) in taps.iter().enumerate() {
        for x in 0..out_w {
            for c in 0..3 {
                let mut s = half;
                for (j, &kj) in k.iter().enumerate() {
                    s += horizontal[((y0 + j) * out_w + x) * 3 + c] as i64 * kj as i64;
                }
                out[(y * out_w + x) * 3 + c] = clip8(s);
            }
        }
    }
    out
}

/// `openpi_client.image_tools.resize_with_pad(img, out, out)` for a square RGB8 frame (the
/// aspect is kept, so a square frame is only resized; unchanged when already `out`²).
pub fn resize_with_pad_square(rgb: &[u8], size: usize, out: usize) -> Vec<u8> {
    if size == out {
        return rgb.to_vec();
    }
    pil_resize_bilinear(rgb, size, size, out, out)
}

/// The observation map openpi's LIBERO client sends for `obs` (frames in the policy's
/// orientation, i.e. already rotated 180°, at any square size).
pub fn client_observation(obs: &Observation) -> Value {
    let mut entries = Vec::new();
    if let Some(f) = &obs.frames {
        for (key, frame) in [(IMAGE, &f.agentview), (WRIST_IMAGE, &f.wrist)] {
            let img = resize_with_pad_square(frame, f.size, SEND_SIZE);
            entries.push((
                key,
                NdArray::from_u8(&[SEND_SIZE, SEND_SIZE, 3], &img).to_value(),
            ));
        }
    }
    entries.push((STATE, NdArray::from_f64(&[8], &obs.state).to_value()));
    entries.push((PROMPT, Value::from(obs.instruction.as_str())));
    str_map(entries)
}

/// What a server reads of one request.
#[derive(Clone, Debug)]
pub struct Request {
    pub state: [f64; 8],
    pub prompt: String,
    pub frames: Option<Frames>,
}

/// A request error that names the key.
fn key_err(key: &str, msg: impl std::fmt::Display) -> String {
    format!("observation key `{key}`: {msg}")
}

fn image(map: &Value, key: &str) -> Result<(usize, Vec<u8>), String> {
    let v = get(map, key).ok_or_else(|| key_err(key, "missing"))?;
    let a = NdArray::from_value(v)
        .map_err(|e| key_err(key, e))?
        .ok_or_else(|| key_err(key, "not a numpy array"))?;
    if a.dtype != "|u1" {
        return Err(key_err(
            key,
            format!(
                "dtype {} (expected |u1: uint8 RGB, height × width × 3)",
                a.dtype
            ),
        ));
    }
    match a.shape[..] {
        [h, w, 3] if h == w && h > 0 => Ok((h, a.data)),
        [h, w, 3] => Err(key_err(
            key,
            format!(
                "shape ({h}, {w}, 3) is not square: pad it to a square (openpi's resize_with_pad) before sending"
            ),
        )),
        _ => Err(key_err(
            key,
            format!("shape {:?} (expected (H, W, 3) RGB, channels last)", a.shape),
        )),
    }
}

/// Parses an observation map; `frames` says whether the policy reads the two cameras.
pub fn parse_request(map: &Value, frames: bool) -> Result<Request, String> {
    if map.as_map().is_none() {
        return Err("the request is not a msgpack map of observation keys".into());
    }
    let sv = get(map, STATE).ok_or_else(|| key_err(STATE, "missing"))?;
    let s = NdArray::from_value(sv)
        .map_err(|e| key_err(STATE, e))?
        .ok_or_else(|| key_err(STATE, "not a numpy array"))?;
    if !s.is_float() || s.shape.iter().product::<usize>() != 8 || s.shape.len() > 2 {
        return Err(key_err(
            STATE,
            format!(
                "{} {:?} (expected a float array of 8: eef position, axis-angle, gripper joints)",
                s.dtype, s.shape
            ),
        ));
    }
    let sv = s.to_f64();
    let state: [f64; 8] = std::array::from_fn(|i| sv[i]);
    let prompt = match get(map, PROMPT) {
        Some(Value::String(p)) => p
            .as_str()
            .ok_or_else(|| key_err(PROMPT, "not valid UTF-8"))?
            .to_string(),
        Some(Value::Binary(b)) => {
            String::from_utf8(b.clone()).map_err(|_| key_err(PROMPT, "not valid UTF-8"))?
        }
        Some(_) => return Err(key_err(PROMPT, "not a string")),
        None => return Err(key_err(PROMPT, "missing")),
    };
    let frames = if frames {
        let (size, agentview) = image(map, IMAGE)?;
        let (wsize, wrist) = image(map, WRIST_IMAGE)?;
        if wsize != size {
            return Err(key_err(
                WRIST_IMAGE,
                format!("{wsize}² while {IMAGE} is {size}² (both cameras share one size)"),
            ));
        }
        Some(Frames {
            size,
            agentview,
            wrist,
        })
    } else {
        None
    };
    Ok(Request {
        state,
        prompt,
        frames,
    })
}

/// The action chunk of a reply: `actions` (H, 7) of any float dtype.
pub fn parse_actions(reply: &Value) -> Result<Vec<[f64; 7]>, String> {
    let v = get(reply, "actions").ok_or("the reply has no `actions`")?;
    let a = NdArray::from_value(v)
        .map_err(|e| format!("reply `actions`: {e}"))?
        .ok_or("reply `actions` is not a numpy array")?;
    match a.shape[..] {
        [h, 7] if h > 0 && a.is_float() => {
            let v = a.to_f64();
            Ok(v.chunks_exact(7)
                .map(|c| std::array::from_fn(|i| c[i]))
                .collect())
        }
        _ => Err(format!(
            "reply `actions` is {} {:?}, expected a float (H, 7) chunk of LIBERO actions",
            a.dtype, a.shape
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pil_taps_sum_to_one_and_identity_is_identity() {
        for (i, o) in [(256, 224), (224, 256), (7, 3), (3, 7)] {
            for (_, k) in pil_bilinear_taps(i, o) {
                let s: i64 = k.iter().map(|&v| v as i64).sum();
                assert!(
                    (s - (1 << PRECISION_BITS)).abs() <= k.len() as i64,
                    "{i}->{o}"
                );
            }
        }
        let img: Vec<u8> = (0..5 * 5 * 3).map(|i| (i * 7 % 256) as u8).collect();
        assert_eq!(pil_resize_bilinear(&img, 5, 5, 5, 5), img);
        // a constant image stays constant
        let flat = vec![200u8; 256 * 256 * 3];
        assert!(resize_with_pad_square(&flat, 256, 224)
            .iter()
            .all(|&v| v == 200));
    }

    #[test]
    fn requests_name_the_bad_key() {
        let good = |state: NdArray| {
            str_map(vec![
                (IMAGE, NdArray::from_u8(&[4, 4, 3], &[0; 48]).to_value()),
                (
                    WRIST_IMAGE,
                    NdArray::from_u8(&[4, 4, 3], &[0; 48]).to_value(),
                ),
                (STATE, state.to_value()),
                (PROMPT, Value::from("open the drawer")),
            ])
        };
        let r = parse_request(&good(NdArray::from_f32(&[8], &[0.5; 8])), true).unwrap();
        assert_eq!(r.state[0], 0.5);
        assert_eq!(r.frames.unwrap().size, 4);
        let e = parse_request(&good(NdArray::from_f32(&[7], &[0.5; 7])), true).unwrap_err();
        assert!(e.contains("observation/state"), "{e}");
        let mut m = good(NdArray::from_f32(&[8], &[0.5; 8]));
        if let Value::Map(entries) = &mut m {
            entries.retain(|(k, _)| k.as_str() != Some(WRIST_IMAGE));
        }
        let e = parse_request(&m, true).unwrap_err();
        assert!(
            e.contains("observation/wrist_image") && e.contains("missing"),
            "{e}"
        );
        // without frames the images are not read
        assert!(parse_request(&m, false).is_ok());
    }
}
