//! What the CPU can do, found at run time without `std` (whose feature macro a `no_std` crate cannot
//! use), so one x86-64 build runs everywhere and uses AVX2, or AVX-512 VNNI, where there is one.

#[cfg(target_arch = "x86_64")]
use core::sync::atomic::{AtomicU8, Ordering};

/// Whether the CPU and the operating system support AVX2 (CPUID leaf 7 and the AVX state enabled in
/// XCR0); detected once, then read from a cache.
#[cfg(target_arch = "x86_64")]
pub(crate) fn has_avx2() -> bool {
    static KNOWN: AtomicU8 = AtomicU8::new(0);
    cached(&KNOWN, || detect(XCR0_AVX, LEAF7_EBX_AVX2, 0))
}

/// Whether the CPU and the operating system support AVX2 and the AVX-512 subsets the VNNI kernels use
/// (F, BW, VL and VNNI, with the opmask and ZMM state enabled in XCR0); detected once, then cached.
#[cfg(target_arch = "x86_64")]
pub(crate) fn has_avx512_vnni() -> bool {
    static KNOWN: AtomicU8 = AtomicU8::new(0);
    cached(&KNOWN, || detect(XCR0_AVX | XCR0_AVX512, LEAF7_EBX_AVX2 | LEAF7_EBX_AVX512, LEAF7_ECX_AVX512_VNNI))
}

/// Whether the CPU and the operating system support AVX-512 F, BW, VL and VBMI (the byte permutes of the
/// table lookup); detected once, then cached.
#[cfg(target_arch = "x86_64")]
pub(crate) fn has_avx512_vbmi() -> bool {
    static KNOWN: AtomicU8 = AtomicU8::new(0);
    cached(&KNOWN, || detect(XCR0_AVX | XCR0_AVX512, LEAF7_EBX_AVX512, LEAF7_ECX_AVX512_VBMI))
}

/// XCR0's SSE and AVX state bits.
#[cfg(target_arch = "x86_64")]
const XCR0_AVX: u64 = 0b110;
/// XCR0's opmask, ZMM_Hi256 and Hi16_ZMM state bits.
#[cfg(target_arch = "x86_64")]
const XCR0_AVX512: u64 = 0b1110_0000;
/// CPUID leaf 7 EBX: AVX2.
#[cfg(target_arch = "x86_64")]
const LEAF7_EBX_AVX2: u32 = 1 << 5;
/// CPUID leaf 7 EBX: AVX512F, AVX512BW and AVX512VL.
#[cfg(target_arch = "x86_64")]
const LEAF7_EBX_AVX512: u32 = (1 << 16) | (1 << 30) | (1 << 31);
/// CPUID leaf 7 ECX: AVX512_VBMI.
#[cfg(target_arch = "x86_64")]
const LEAF7_ECX_AVX512_VBMI: u32 = 1 << 1;
/// CPUID leaf 7 ECX: AVX512_VNNI.
#[cfg(target_arch = "x86_64")]
const LEAF7_ECX_AVX512_VNNI: u32 = 1 << 11;

/// `detect()` run once and its answer kept in `known` (0: not yet known, 1: no, 2: yes).
#[cfg(target_arch = "x86_64")]
fn cached(known: &AtomicU8, detect: impl FnOnce() -> bool) -> bool {
    match known.load(Ordering::Relaxed) {
        1 => false,
        2 => true,
        _ => {
            let yes = detect();
            known.store(if yes { 2 } else { 1 }, Ordering::Relaxed);
            yes
        }
    }
}

/// Whether the OS saves every state component of `xcr0_bits` and CPUID leaf 7 reports every bit of
/// `ebx_bits` and `ecx_bits`.
#[cfg(target_arch = "x86_64")]
fn detect(xcr0_bits: u64, ebx_bits: u32, ecx_bits: u32) -> bool {
    use core::arch::x86_64::{__cpuid, __cpuid_count};
    let leaf1 = __cpuid(1);
    let (osxsave, avx) = (leaf1.ecx & (1 << 27) != 0, leaf1.ecx & (1 << 28) != 0);
    if !(osxsave && avx) || __cpuid(0).eax < 7 {
        return false;
    }
    // SAFETY: OSXSAVE is set: the CPU has XSAVE and the OS enabled XGETBV.
    let xcr0 = unsafe { xcr0() };
    let leaf7 = __cpuid_count(7, 0);
    xcr0 & xcr0_bits == xcr0_bits && leaf7.ebx & ebx_bits == ebx_bits && leaf7.ecx & ecx_bits == ecx_bits
}

/// XCR0, the state components the OS saves.
///
/// # Safety
/// The CPU must have XSAVE with OSXSAVE set (CPUID leaf 1).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "xsave")]
unsafe fn xcr0() -> u64 {
    // SAFETY: the caller checked OSXSAVE.
    unsafe { core::arch::x86_64::_xgetbv(0) }
}

#[cfg(all(test, target_arch = "x86_64"))]
mod tests {
    extern crate std;

    #[test]
    fn detection_agrees_with_std() {
        assert_eq!(super::has_avx2(), std::arch::is_x86_feature_detected!("avx2"));
        assert_eq!(super::has_avx2(), std::arch::is_x86_feature_detected!("avx2"), "and cached");
        let std_vnni = std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512bw")
            && std::arch::is_x86_feature_detected!("avx512vl")
            && std::arch::is_x86_feature_detected!("avx512vnni");
        assert_eq!(super::has_avx512_vnni(), std_vnni, "AVX2 + AVX-512 F, BW, VL, VNNI");
        assert_eq!(super::has_avx512_vnni(), std_vnni, "and cached");
        let std_vbmi = std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512bw")
            && std::arch::is_x86_feature_detected!("avx512vl")
            && std::arch::is_x86_feature_detected!("avx512vbmi");
        assert_eq!(super::has_avx512_vbmi(), std_vbmi, "AVX-512 F, BW, VL, VBMI");
    }
}
