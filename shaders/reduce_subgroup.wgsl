// Workgroup reductions with subgroup operations, for adapters with wgpu's SUBGROUP feature
// (engine/src/kernels.rs puts this file where reduce.wgsl would be; Context::
// subgroup_reductions; naga 30 takes subgroup operations without `enable subgroups;`). The same functions as reduce.wgsl: each subgroup reduces
// in registers, its first invocation writes the partial to red[subgroup_id], and every
// invocation combines the num_subgroups partials in index order, two barriers per reduction.
// No subgroup size is assumed: num_subgroups ≤ WG for any size, and a subgroup's operation
// covers exactly its active invocations. The summation order differs from the tree's (f32
// rounding), so the choice is the context's, like the other kernel choices.

struct Invocation {
    @builtin(local_invocation_index) index: u32,
    @builtin(subgroup_id) subgroup: u32,
    @builtin(num_subgroups) subgroups: u32,
    @builtin(subgroup_invocation_id) lane: u32,
}

fn workgroup_sum(v: f32, id: Invocation) -> f32 {
    let s = subgroupAdd(v);
    if (id.lane == 0u) { red[id.subgroup] = s; }
    workgroupBarrier();
    var total = red[0];
    for (var k = 1u; k < id.subgroups; k = k + 1u) { total = total + red[k]; }
    workgroupBarrier();
    return total;
}

fn workgroup_max(v: f32, id: Invocation) -> f32 {
    let s = subgroupMax(v);
    if (id.lane == 0u) { red[id.subgroup] = s; }
    workgroupBarrier();
    var m = red[0];
    for (var k = 1u; k < id.subgroups; k = k + 1u) { m = max(m, red[k]); }
    workgroupBarrier();
    return m;
}
