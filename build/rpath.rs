// Shared build script of the crates whose binaries or tests link libmujoco: embed its directory
// (MUJOCO_DYNAMIC_LINK_DIR, set in .cargo/config.toml) as an rpath.
fn main() {
    embed_mujoco_rpath();
}

pub fn embed_mujoco_rpath() {
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if let Ok(dir) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        println!("cargo::rustc-link-arg=-Wl,-rpath,{dir}");
    }
}
