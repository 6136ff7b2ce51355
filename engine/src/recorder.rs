//! Command recording: a whole forward goes into one command encoder and one compute pass, with
//! no per-op submit; readbacks are copies appended after the pass and mapped after the single
//! submit.

use std::sync::{Arc, Mutex};

use crate::context::Context;
use crate::error::{Error, Result};
use crate::kernels::{Kernel, Slot};
use crate::pool::PooledBuffer;
use crate::tensor::{decode_to_f32, DType, Tensor};

const PARAM_CHUNK: u64 = 64 * 1024;

/// A buffer bound to a kernel slot: a tensor, or nothing (the context's dummy buffer).
#[derive(Clone, Copy)]
pub(crate) enum Arg<'a> {
    T(&'a Tensor),
    Unused,
}

struct ParamChunk {
    buffer: Arc<PooledBuffer>,
    bytes: Vec<u8>,
}

struct PendingRead {
    src: Arc<PooledBuffer>,
    bytes: u64,
    staging: Arc<PooledBuffer>,
    slot: Arc<ReadSlot>,
}

#[derive(Default)]
struct ReadSlot {
    submission: Mutex<Option<wgpu::SubmissionIndex>>,
    mapped: Mutex<Option<std::result::Result<(), wgpu::BufferAsyncError>>>,
}

/// A pending copy of a tensor to the host, usable after its recorder has submitted.
pub struct Readback {
    ctx: Context,
    staging: Arc<PooledBuffer>,
    bytes: u64,
    dtype: DType,
    shape: Vec<usize>,
    slot: Arc<ReadSlot>,
}

/// What a submit reports.
#[derive(Clone, Debug)]
pub struct Submitted {
    pub dispatches: u32,
    pub index: wgpu::SubmissionIndex,
}

pub struct Recorder {
    ctx: Context,
    label: String,
    encoder: Option<wgpu::CommandEncoder>,
    pass: Option<wgpu::ComputePass<'static>>,
    params: Vec<ParamChunk>,
    align: u64,
    keep: Vec<Arc<PooledBuffer>>,
    reads: Vec<PendingRead>,
    dispatches: u32,
    /// The entry point of every dispatch, in order (which kernel variant an op chose).
    entries: Vec<&'static str>,
    timestamps: Option<(wgpu::QuerySet, u32)>,
    /// Per-dispatch timestamps ([`Recorder::enable_profile`]): query 0 at the pass's start,
    /// query i + 1 after dispatch i, up to the query set's size.
    profile: Option<wgpu::QuerySet>,
}

/// The most dispatches a profiled recording times (wgpu's limit on a query set's size, less
/// the pass's start); later dispatches run untimed.
pub const PROFILE_QUERIES: u32 = 4095;

/// GPU time per kernel of a profiled recording ([`Recorder::submit_profiled`]): the time
/// between the timestamps written after consecutive dispatches (in-order execution, as
/// lavapipe runs them; on GPUs that overlap independent dispatches it is approximate).
#[derive(Clone, Debug, Default)]
pub struct Profile {
    /// (entry point, dispatches, seconds), most time first.
    pub kernels: Vec<(String, u32, f64)>,
    pub timed_dispatches: u32,
    pub seconds: f64,
}

impl Context {
    /// Starts recording; nothing runs until [`Recorder::submit`].
    pub fn recorder(&self, label: &str) -> Recorder {
        Recorder::new(self, label)
    }

    /// Blocking convenience: reads a tensor back with its own submit.
    pub fn read_f32(&self, t: &Tensor) -> Result<Vec<f32>> {
        let mut rec = self.recorder("read");
        let r = rec.read(t);
        rec.submit();
        r.wait()
    }
}

impl Recorder {
    fn new(ctx: &Context, label: &str) -> Self {
        let encoder = ctx
            .device()
            .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some(label) });
        Self {
            ctx: ctx.clone(),
            label: label.to_string(),
            encoder: Some(encoder),
            pass: None,
            params: Vec::new(),
            align: ctx.limits().min_uniform_buffer_offset_alignment.max(16) as u64,
            keep: Vec::new(),
            reads: Vec::new(),
            dispatches: 0,
            entries: Vec::new(),
            timestamps: None,
            profile: None,
        }
    }

    pub fn context(&self) -> &Context {
        &self.ctx
    }

    /// The entry points dispatched so far, in order.
    pub fn dispatched_entries(&self) -> &[&'static str] {
        &self.entries
    }

    /// Dispatches recorded so far.
    pub fn dispatches(&self) -> u32 {
        self.dispatches
    }

    /// Writes a GPU timestamp at the start and end of the pass when the device supports
    /// timestamps inside passes; [`Recorder::submit_timed`] returns the elapsed time.
    pub fn enable_timestamps(&mut self) -> bool {
        let f = self.ctx.features();
        if !f.contains(
            wgpu::Features::TIMESTAMP_QUERY | wgpu::Features::TIMESTAMP_QUERY_INSIDE_PASSES,
        ) {
            return false;
        }
        if self.timestamps.is_none() {
            let qs = self
                .ctx
                .device()
                .create_query_set(&wgpu::QuerySetDescriptor {
                    label: Some("paravla timestamps"),
                    ty: wgpu::QueryType::Timestamp,
                    count: 2,
                });
            self.timestamps = Some((qs, 0));
        }
        true
    }

    /// Times every dispatch with GPU timestamps (the device needs timestamps inside passes);
    /// [`Recorder::submit_profiled`] returns the time per kernel. Call before the first
    /// dispatch.
    pub fn enable_profile(&mut self) -> bool {
        let f = self.ctx.features();
        if !f.contains(
            wgpu::Features::TIMESTAMP_QUERY | wgpu::Features::TIMESTAMP_QUERY_INSIDE_PASSES,
        ) || self.pass.is_some()
        {
            return false;
        }
        self.profile = Some(
            self.ctx
                .device()
                .create_query_set(&wgpu::QuerySetDescriptor {
                    label: Some("paravla profile"),
                    ty: wgpu::QueryType::Timestamp,
                    count: PROFILE_QUERIES + 1,
                }),
        );
        true
    }

    fn pass(&mut self) -> &mut wgpu::ComputePass<'static> {
        if self.pass.is_none() {
            let enc = self.encoder.as_mut().expect("recorder already submitted");
            let mut pass = enc
                .begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: Some(&self.label),
                    timestamp_writes: None,
                })
                .forget_lifetime();
            if let Some((qs, _)) = &self.timestamps {
                pass.write_timestamp(qs, 0);
            }
            if let Some(qs) = &self.profile {
                pass.write_timestamp(qs, 0);
            }
            self.pass = Some(pass);
        }
        self.pass.as_mut().unwrap()
    }

    /// Copies `params` into this recording's uniform arena; returns (chunk, offset).
    fn push_params(&mut self, params: &[u8]) -> (usize, u64) {
        let need = (params.len() as u64).max(16);
        let fits = self.params.last().map(|c| {
            (c.bytes.len() as u64).div_ceil(self.align) * self.align + need <= PARAM_CHUNK
        });
        if fits != Some(true) {
            let buffer = self.ctx.inner.pool.get(
                PARAM_CHUNK,
                wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
                "paravla params",
            );
            self.params.push(ParamChunk {
                buffer,
                bytes: Vec::with_capacity(PARAM_CHUNK as usize),
            });
        }
        let align = self.align as usize;
        let chunk = self.params.last_mut().unwrap();
        let offset = chunk.bytes.len().div_ceil(align) * align;
        chunk.bytes.resize(offset, 0);
        chunk.bytes.extend_from_slice(params);
        chunk.bytes.resize(offset + need as usize, 0);
        (self.params.len() - 1, offset as u64)
    }

    /// Records one dispatch of `kernel` with its parameter block, override constants and
    /// buffers (binding i + 1 = `args[i]`).
    pub(crate) fn dispatch<P: bytemuck::Pod>(
        &mut self,
        kernel: &Kernel<P>,
        overrides: &[(&'static str, f64)],
        params: &P,
        args: &[Arg<'_>],
        groups: [u32; 3],
    ) -> Result<()> {
        let k = &kernel.def;
        let params = bytemuck::bytes_of(params);
        debug_assert_eq!(
            args.len() + 1,
            k.bindings.len(),
            "{}: argument count",
            k.entry
        );
        let max_dim = self.ctx.limits().max_compute_workgroups_per_dimension;
        if groups.iter().any(|&g| g > max_dim) {
            return Err(Error::Limit(format!(
                "{}: {groups:?} workgroups exceed {max_dim} per dimension",
                k.entry
            )));
        }
        if groups.contains(&0) {
            return Ok(());
        }
        let max_binding = self.ctx.limits().max_storage_buffer_binding_size;
        for (i, a) in args.iter().enumerate() {
            if let Arg::T(t) = a {
                if t.bytes() > max_binding {
                    return Err(Error::Limit(format!(
                        "{}: binding {} is {} B, above the device's {} B storage binding",
                        k.entry,
                        i + 1,
                        t.bytes(),
                        max_binding
                    )));
                }
            }
        }
        // Outputs must not alias inputs (wgpu forbids read + read_write of one buffer).
        for (i, a) in args.iter().enumerate() {
            if let (Arg::T(out), Slot::ReadWrite) = (a, k.bindings[i + 1]) {
                for (j, b) in args.iter().enumerate() {
                    if let Arg::T(inp) = b {
                        if i != j && inp.same_buffer(out) {
                            return Err(Error::Shape {
                                op: k.entry,
                                message: format!(
                                    "output (binding {}) aliases input binding {}",
                                    i + 1,
                                    j + 1
                                ),
                            });
                        }
                    }
                }
            }
        }
        let pipeline = self.ctx.pipeline(k, overrides)?;
        let (chunk, offset) = self.push_params(params);
        let dummy = self.ctx.inner.dummy.clone();
        let param_buf = self.params[chunk].buffer.clone();
        let mut entries = vec![wgpu::BindGroupEntry {
            binding: 0,
            resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                buffer: param_buf.buffer(),
                offset,
                size: Some(std::num::NonZeroU64::new((params.len() as u64).max(16)).unwrap()),
            }),
        }];
        let scratch: Vec<Option<Arc<PooledBuffer>>> = args
            .iter()
            .enumerate()
            .map(|(i, a)| {
                (matches!(a, Arg::Unused) && k.bindings[i + 1] == Slot::ReadWrite).then(|| {
                    self.ctx.inner.pool.get(
                        16,
                        crate::tensor::STORAGE_USAGE,
                        "paravla unused output",
                    )
                })
            })
            .collect();
        for (i, a) in args.iter().enumerate() {
            if k.bindings[i + 1] == Slot::Absent {
                debug_assert!(
                    matches!(a, Arg::Unused),
                    "{}: binding {} is absent",
                    k.entry,
                    i + 1
                );
                continue;
            }
            let resource = match a {
                Arg::T(t) => wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                    buffer: t.buffer(),
                    offset: 0,
                    size: Some(std::num::NonZeroU64::new(t.bytes().max(4)).unwrap()),
                }),
                // an unused output gets a scratch buffer of its own: the shared dummy may
                // also sit in a read-only slot of this dispatch
                Arg::Unused if scratch[i].is_some() => {
                    scratch[i].as_ref().unwrap().buffer().as_entire_binding()
                }
                Arg::Unused => dummy.as_entire_binding(),
            };
            entries.push(wgpu::BindGroupEntry {
                binding: i as u32 + 1,
                resource,
            });
        }
        let bind_group = self
            .ctx
            .device()
            .create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some(k.entry),
                layout: &pipeline.layout,
                entries: &entries,
            });
        for a in args {
            if let Arg::T(t) = a {
                self.keep.push(t.buf.clone());
            }
        }
        self.keep.extend(scratch.into_iter().flatten());
        let stamp = self
            .profile
            .clone()
            .filter(|_| self.dispatches < PROFILE_QUERIES)
            .map(|qs| (qs, self.dispatches + 1));
        let pass = self.pass();
        pass.set_pipeline(&pipeline.pipeline);
        pass.set_bind_group(0, &bind_group, &[]);
        pass.dispatch_workgroups(groups[0], groups[1], groups[2]);
        if let Some((qs, i)) = stamp {
            pass.write_timestamp(&qs, i);
        }
        self.dispatches += 1;
        self.entries.push(k.entry);
        Ok(())
    }

    /// Schedules a copy of `t` to the host after everything recorded so far.
    pub fn read(&mut self, t: &Tensor) -> Readback {
        let bytes = t.bytes().max(4);
        let staging = self.ctx.inner.pool.get(
            bytes,
            wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            "paravla readback",
        );
        let slot = Arc::new(ReadSlot::default());
        self.reads.push(PendingRead {
            src: t.buf.clone(),
            bytes,
            staging: staging.clone(),
            slot: slot.clone(),
        });
        Readback {
            ctx: self.ctx.clone(),
            staging,
            bytes,
            dtype: t.dtype(),
            shape: t.shape().to_vec(),
            slot,
        }
    }

    /// Ends the pass, appends the readback copies and submits once.
    pub fn submit(self) -> Submitted {
        self.finish(false).0
    }

    /// As [`Recorder::submit`], then waits and returns the pass's GPU time in seconds when
    /// timestamps were enabled.
    pub fn submit_timed(self) -> (Submitted, Option<f64>) {
        self.finish(true)
    }

    /// As [`Recorder::submit`], then waits and returns the GPU time per kernel when
    /// [`Recorder::enable_profile`] was on.
    pub fn submit_profiled(mut self) -> (Submitted, Option<Profile>) {
        let Some(qs) = self.profile.take() else {
            return (self.submit(), None);
        };
        let n = self.dispatches.min(PROFILE_QUERIES);
        let entries = self.entries.clone();
        if let Some(pass) = self.pass.take() {
            drop(pass);
        }
        let out = {
            let enc = self.encoder.as_mut().expect("recorder already submitted");
            resolve_timestamps(&self.ctx, enc, &qs, n + 1)
        };
        let ctx = self.ctx.clone();
        let (sub, _) = self.finish(false);
        let Some(t) = read_timestamps(&ctx, &out) else {
            return (sub, None);
        };
        let period = ctx.queue().get_timestamp_period() as f64 * 1e-9;
        let mut by: std::collections::HashMap<&str, (u32, f64)> = Default::default();
        for i in 0..n as usize {
            let dt = t[i + 1].saturating_sub(t[i]) as f64 * period;
            let e = by.entry(entries[i]).or_default();
            e.0 += 1;
            e.1 += dt;
        }
        let mut kernels: Vec<(String, u32, f64)> = by
            .into_iter()
            .map(|(k, (c, s))| (k.to_string(), c, s))
            .collect();
        kernels.sort_by(|a, b| b.2.partial_cmp(&a.2).unwrap());
        let profile = Profile {
            seconds: t[n as usize].saturating_sub(t[0]) as f64 * period,
            timed_dispatches: n,
            kernels,
        };
        (sub, Some(profile))
    }

    fn finish(mut self, timed: bool) -> (Submitted, Option<f64>) {
        let ts = self.timestamps.take();
        if let Some(mut pass) = self.pass.take() {
            if let Some((qs, _)) = &ts {
                pass.write_timestamp(qs, 1);
            }
            drop(pass);
        }
        let mut enc = self.encoder.take().unwrap();
        for r in &self.reads {
            enc.copy_buffer_to_buffer(r.src.buffer(), 0, r.staging.buffer(), 0, r.bytes);
        }
        let ts_read = ts
            .as_ref()
            .map(|(qs, _)| resolve_timestamps(&self.ctx, &mut enc, qs, 2));
        for c in &self.params {
            self.ctx
                .queue()
                .write_buffer(c.buffer.buffer(), 0, &c.bytes);
        }
        let index = self.ctx.queue().submit([enc.finish()]);
        for r in self.reads.drain(..) {
            *r.slot.submission.lock().unwrap() = Some(index.clone());
            let slot = r.slot.clone();
            r.staging
                .buffer()
                .slice(..r.bytes)
                .map_async(wgpu::MapMode::Read, move |res| {
                    *slot.mapped.lock().unwrap() = Some(res);
                });
        }
        let mut seconds = None;
        if timed {
            let _ = self.ctx.device().poll(wgpu::PollType::Wait {
                submission_index: Some(index.clone()),
                timeout: None,
            });
            if let Some(t) = ts_read.and_then(|out| read_timestamps(&self.ctx, &out)) {
                let period = self.ctx.queue().get_timestamp_period() as f64;
                seconds = Some(t[1].saturating_sub(t[0]) as f64 * period * 1e-9);
            }
        }
        // Bound buffers may return to the pool now: later writes are ordered after this submit.
        self.keep.clear();
        (
            Submitted {
                dispatches: self.dispatches,
                index,
            },
            seconds,
        )
    }
}

/// Records the resolve of queries `0..count` of `qs` into a mappable buffer.
fn resolve_timestamps(
    ctx: &Context,
    enc: &mut wgpu::CommandEncoder,
    qs: &wgpu::QuerySet,
    count: u32,
) -> wgpu::Buffer {
    let bytes = 8 * count as u64;
    let buffer = |label, usage| {
        ctx.device().create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size: bytes,
            usage,
            mapped_at_creation: false,
        })
    };
    let resolve = buffer(
        "timestamps",
        wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
    );
    let out = buffer(
        "timestamps read",
        wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
    );
    enc.resolve_query_set(qs, 0..count, &resolve, 0);
    enc.copy_buffer_to_buffer(&resolve, 0, &out, 0, bytes);
    out
}

/// The ticks [`resolve_timestamps`] copied out, once the submit that holds them is done.
fn read_timestamps(ctx: &Context, out: &wgpu::Buffer) -> Option<Vec<u64>> {
    let slice = out.slice(..);
    slice.map_async(wgpu::MapMode::Read, |_| {});
    let _ = ctx.device().poll(wgpu::PollType::Wait {
        submission_index: None,
        timeout: None,
    });
    let view = slice.get_mapped_range().ok()?;
    Some(bytemuck::cast_slice(&view).to_vec())
}

impl Readback {
    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    /// Waits for the submit that holds this copy and returns the values as f32.
    pub fn wait(self) -> Result<Vec<f32>> {
        let index = self
            .slot
            .submission
            .lock()
            .unwrap()
            .clone()
            .ok_or_else(|| {
                Error::Readback("the recorder holding this readback was never submitted".into())
            })?;
        loop {
            if let Some(res) = self.slot.mapped.lock().unwrap().take() {
                res.map_err(|e| Error::Readback(e.to_string()))?;
                break;
            }
            self.ctx
                .device()
                .poll(wgpu::PollType::Wait {
                    submission_index: Some(index.clone()),
                    timeout: None,
                })
                .map_err(|e| Error::Readback(e.to_string()))?;
        }
        let len: usize = self.shape.iter().product();
        let buf = self.staging.buffer();
        let out = {
            let view = buf
                .slice(..self.bytes)
                .get_mapped_range()
                .map_err(|e| Error::Readback(e.to_string()))?;
            decode_to_f32(self.dtype, &view, len)
        };
        buf.unmap();
        Ok(out)
    }
}
