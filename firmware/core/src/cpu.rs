//! What the CPU can do, found at run time without `std` (whose feature macro a `no_std` crate cannot
//! use), so one x86-64 build runs everywhere and uses AVX2 where there is one.

/// Whether the CPU and the operating system support AVX2 (CPUID leaf 7 and the AVX state enabled in
/// XCR0); detected once, then read from a cache.
#[cfg(target_arch = "x86_64")]
pub(crate) fn has_avx2() -> bool {
    use core::sync::atomic::{AtomicU8, Ordering};
    // 0: not yet known, 1: no, 2: yes.
    static KNOWN: AtomicU8 = AtomicU8::new(0);
    match KNOWN.load(Ordering::Relaxed) {
        1 => false,
        2 => true,
        _ => {
            let yes = detect_avx2();
            KNOWN.store(if yes { 2 } else { 1 }, Ordering::Relaxed);
            yes
        }
    }
}

#[cfg(target_arch = "x86_64")]
fn detect_avx2() -> bool {
    use core::arch::x86_64::{__cpuid, __cpuid_count};
    let leaf1 = __cpuid(1);
    let (osxsave, avx) = (leaf1.ecx & (1 << 27) != 0, leaf1.ecx & (1 << 28) != 0);
    if !(osxsave && avx) || __cpuid(0).eax < 7 {
        return false;
    }
    // SAFETY: OSXSAVE is set: the CPU has XSAVE and the OS enabled XGETBV.
    let xcr0 = unsafe { xcr0() };
    // XMM and YMM state saved by the OS.
    xcr0 & 0b110 == 0b110 && __cpuid_count(7, 0).ebx & (1 << 5) != 0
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
    }
}
