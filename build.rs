// Bakes the libtorch library folder into the binaries' run path, so `gaze` and the
// test binaries find libtorch_cpu.so without LD_LIBRARY_PATH. torch-sys exports the
// folder as DEP_TCH_LIBTORCH_LIB because it is a direct dependency.
fn main() {
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    if let Ok(lib) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{lib}");
    }
}
