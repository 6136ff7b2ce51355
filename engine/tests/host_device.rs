//! Embedding: a host application creates the wgpu device; paravla records into its queue and
//! reads a result back without creating a device of its own.

use engine::ops::{self, Activation, Epilogue};
use engine::Context;

#[test]
fn engine_runs_on_a_host_created_device() {
    let mut desc = wgpu::InstanceDescriptor::new_without_display_handle_from_env();
    desc.backends = wgpu::Backends::PRIMARY | wgpu::Backends::GL;
    let instance = wgpu::Instance::new(desc);
    let adapter =
        pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions::default()))
            .expect("an adapter");
    let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
        label: Some("host app"),
        required_limits: adapter.limits(),
        ..Default::default()
    }))
    .unwrap();

    let ctx = Context::from_device(device.clone(), queue.clone()).unwrap();
    assert!(ctx.is_host_provided());

    // The host's own buffer is still usable beside paravla's work on the same queue.
    let host_buf = device.create_buffer(&wgpu::BufferDescriptor {
        label: None,
        size: 64,
        usage: wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    });
    queue.write_buffer(&host_buf, 0, &[1u8; 64]);

    let x = ctx
        .upload_f32(&[2, 3], &[1.0, -2.0, 3.0, 0.5, 0.25, -1.0])
        .unwrap();
    let w = ctx
        .upload_f32(&[2, 3], &[0.5, 1.0, -1.0, 2.0, 0.0, 1.0])
        .unwrap();
    let b = ctx.upload_f32(&[2], &[0.25, -0.5]).unwrap();
    let mut rec = ctx.recorder("host");
    let y = ops::linear(&mut rec, &x, &w, Some(&b), Epilogue::act(Activation::Relu)).unwrap();
    let out = rec.read(&y);
    rec.submit();
    // row 0: [0.5-2-3+0.25, 2+0+3-0.5] = [-4.25 -> 0, 4.5]; row 1: [0.25+0.25+1+0.25, 1+0-1-0.5] = [1.75, -0.5 -> 0]
    assert_eq!(out.wait().unwrap(), vec![0.0, 4.5, 1.75, 0.0]);
}
