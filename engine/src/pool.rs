//! Buffer pool: freed buffers go back to per-(size class, usage) free lists and are reused.
//!
//! A buffer bound by a [`crate::Recorder`] is kept alive by that recorder until it submits, so a
//! buffer is never handed out again (and written with `queue.write_buffer`, which runs before
//! any later submit) while unsubmitted commands still read it.

use std::collections::HashMap;
use std::sync::{Arc, Mutex, Weak};

struct Shared {
    device: wgpu::Device,
    free: Mutex<HashMap<(u64, wgpu::BufferUsages), Vec<wgpu::Buffer>>>,
}

pub(crate) struct BufferPool {
    shared: Arc<Shared>,
}

/// A pooled GPU buffer; dropping it returns it to the pool.
pub struct PooledBuffer {
    buffer: Option<wgpu::Buffer>,
    class: u64,
    usage: wgpu::BufferUsages,
    pool: Weak<Shared>,
}

impl PooledBuffer {
    pub fn buffer(&self) -> &wgpu::Buffer {
        self.buffer.as_ref().expect("live pooled buffer")
    }
    /// Capacity in bytes (the size class, at least what was asked for).
    pub fn capacity(&self) -> u64 {
        self.class
    }
}

impl Drop for PooledBuffer {
    fn drop(&mut self) {
        if let (Some(buf), Some(pool)) = (self.buffer.take(), self.pool.upgrade()) {
            pool.free
                .lock()
                .unwrap()
                .entry((self.class, self.usage))
                .or_default()
                .push(buf);
        }
    }
}

/// Size classes 2^k·{1, 1.25, 1.5, 1.75}: at most 25% slack, few distinct classes.
pub(crate) fn size_class(bytes: u64) -> u64 {
    let b = bytes.max(256);
    let p = 63 - b.leading_zeros() as u64; // 2^p <= b
    let base = 1u64 << p;
    if base == b {
        return b;
    }
    let quarter = (base / 4).max(1);
    let steps = (b - base).div_ceil(quarter);
    base + steps * quarter
}

impl BufferPool {
    pub fn new(device: wgpu::Device) -> Self {
        Self {
            shared: Arc::new(Shared {
                device,
                free: Mutex::new(HashMap::new()),
            }),
        }
    }

    pub fn get(&self, bytes: u64, usage: wgpu::BufferUsages, label: &str) -> Arc<PooledBuffer> {
        let class = size_class(bytes);
        let reused = self
            .shared
            .free
            .lock()
            .unwrap()
            .get_mut(&(class, usage))
            .and_then(|v| v.pop());
        let buffer = reused.unwrap_or_else(|| {
            self.shared.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some(label),
                size: class,
                usage,
                mapped_at_creation: false,
            })
        });
        Arc::new(PooledBuffer {
            buffer: Some(buffer),
            class,
            usage,
            pool: Arc::downgrade(&self.shared),
        })
    }

    pub fn free_bytes(&self) -> u64 {
        self.shared
            .free
            .lock()
            .unwrap()
            .iter()
            .map(|((c, _), v)| c * v.len() as u64)
            .sum()
    }

    pub fn trim(&self) {
        self.shared.free.lock().unwrap().clear();
    }
}

#[cfg(test)]
mod tests {
    use super::size_class;

    #[test]
    fn size_classes_cover_the_request_with_bounded_slack() {
        for bytes in [
            1u64,
            255,
            256,
            257,
            1000,
            1024,
            1025,
            4095,
            65537,
            123_456_789,
        ] {
            let c = size_class(bytes);
            assert!(c >= bytes && c >= 256, "{bytes} -> {c}");
            assert!(
                c as f64 <= (bytes.max(256) as f64) * 1.25 + 1.0,
                "{bytes} -> {c}"
            );
            assert_eq!(c % 4, 0);
        }
        assert_eq!(size_class(1024), 1024);
        assert_eq!(size_class(1025), 1280);
    }
}
