//! A host wgpu application that owns its device and hands it to paravla:
//! `cargo run --example embed_host_device`.

use engine::ops::{self, Activation, Epilogue};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    // The host's own device, created exactly as the host would (paravla plays no part here).
    let instance =
        wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
    let adapter =
        pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions::default()))?;
    let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
        label: Some("host"),
        required_limits: adapter.limits(),
        ..Default::default()
    }))?;

    // paravla records into the host's queue; no second device is created.
    let ctx = engine::Context::from_device(device, queue)?;
    let x = ctx.upload_f32(&[1, 4], &[1.0, 2.0, 3.0, -4.0])?;
    let w = ctx.upload_f32(&[2, 4], &[0.5, 0.5, 0.5, 0.5, -1.0, 0.0, 1.0, 0.0])?; // relu(x·wᵀ) = [1, 2]
    let mut rec = ctx.recorder("host example");
    let y = ops::linear(&mut rec, &x, &w, None, Epilogue::act(Activation::Relu))?;
    let out = rec.read(&y);
    let submitted = rec.submit();
    println!(
        "adapter {} ({:?}): relu(x·wᵀ) = {:?} in {} dispatch(es), one submit",
        ctx.adapter_info().name,
        ctx.backend(),
        out.wait()?,
        submitted.dispatches
    );
    Ok(())
}
