//! Lets binaries and tests that link LibTorch find it at run time without `LD_LIBRARY_PATH`: torch-sys
//! reports its library folder (`DEP_TCH_LIBTORCH_LIB`), and this script records it as an rpath. With the
//! `cuda` feature it also keeps `libtorch_cuda.so`, which the linker drops as unneeded (tch-rs issue #980).
//! Shared by `evpilot-learn` and the `evpilot` CLI (`build = "../learn/build.rs"`).

fn main() {
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    if let Ok(dir) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
    }
    if std::env::var_os("CARGO_FEATURE_CUDA").is_some() {
        println!("cargo:rustc-link-arg=-Wl,--no-as-needed");
        println!("cargo:rustc-link-arg=-ltorch_cuda");
        println!("cargo:rustc-link-arg=-Wl,--as-needed");
    }
}
