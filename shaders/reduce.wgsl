// Workgroup reductions, the portable way (every adapter): a tree in workgroup memory,
// log2(WG) + 2 barriers per reduction. Prepended to the families that reduce (norm, softmax,
// loss, optim; engine/src/kernels.rs) unless the context takes reduce_subgroup.wgsl. Uses the
// family's `const WG` (a power of two) and `var<workgroup> red: array<f32, WG>`.
//
// An entry point takes `id: Invocation` for its invocation's index (and, in the subgroup
// variant, its subgroup's), and every invocation of the workgroup calls a reduction in
// uniform control flow; each returns the workgroup's result to every invocation.

struct Invocation {
    @builtin(local_invocation_index) index: u32,
}

fn workgroup_sum(v: f32, id: Invocation) -> f32 {
    let t = id.index;
    red[t] = v;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s = s >> 1u) {
        if (t < s) { red[t] = red[t] + red[t + s]; }
        workgroupBarrier();
    }
    let total = red[0];
    workgroupBarrier();
    return total;
}

fn workgroup_max(v: f32, id: Invocation) -> f32 {
    let t = id.index;
    red[t] = v;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s = s >> 1u) {
        if (t < s) { red[t] = max(red[t], red[t + s]); }
        workgroupBarrier();
    }
    let m = red[0];
    workgroupBarrier();
    return m;
}
