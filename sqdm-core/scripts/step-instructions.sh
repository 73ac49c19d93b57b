#!/usr/bin/env bash
# Instruction counts of one control step, f32 vs fixed point (Fx), compiled
# for thumbv6m-none-eabi (Cortex-M0/M0+, no FPU) and thumbv7em-none-eabihf
# (Cortex-M4F/M7, single-precision FPU).
#
#   sqdm-core/scripts/step-instructions.sh [TARGET...]
#
# Builds sqdm-core in release with the `probe` feature (the
# `#[inline(never)]` step functions of src/probe.rs), disassembles the rlib
# with llvm-objdump (`rustup component add llvm-tools`) and prints, for each
# probe:
#
#   body    static instructions of the step function plus every crate-
#           internal function it calls, each call site expanded (the
#           `#[inline]` code LLVM kept out of line is counted where called);
#   calls   calls into compiler-rt helpers (`__aeabi_lmul`, `__aeabi_fmul`,
#           `__aeabi_fadd`, ...), by helper and count;
#   helper  static instructions of those helpers (from the compiler_builtins
#           rlib of the toolchain, their own callees included), summed over
#           the calls;
#   total   body + helper.
#
# Static counts include both sides of every branch (the step has no loops),
# so they bound the instructions one step executes from above. Thin LTO is
# switched off for this build: with it the rlib holds only LLVM bitcode;
# it does not change code generation inside the crate (codegen-units = 1).
set -euo pipefail

root="$(cd "$(dirname "$0")/../.." && pwd)"
cd "$root"
targets=("$@")
[ ${#targets[@]} -gt 0 ] || targets=(thumbv6m-none-eabi thumbv7em-none-eabihf)
target_dir="${CARGO_TARGET_DIR:-$root/target}"
sysroot="$(rustc --print sysroot)"
host="$(rustc -vV | sed -n 's/^host: //p')"
objdump="$sysroot/lib/rustlib/$host/bin/llvm-objdump"
filt="$sysroot/lib/rustlib/$host/bin/llvm-cxxfilt"
if [ ! -x "$objdump" ]; then
    echo "llvm-objdump not found: rustup component add llvm-tools" >&2
    exit 1
fi

probes="esc_step_f32 esc_step_fx stc_step_f32 stc_step_fx twodof_step_f32 twodof_step_fx fx_mul"

for target in "${targets[@]}"; do
    CARGO_PROFILE_RELEASE_LTO=false cargo build -q -p sqdm-core --release \
        --features probe --target "$target"
    rlib="$target_dir/$target/release/libsqdm_core.rlib"
    builtins="$(ls "$sysroot"/lib/rustlib/"$target"/lib/libcompiler_builtins-*.rlib)"
    echo "== $target ($(rustc --version))"
    printf '%-16s %6s %7s %7s  %s\n' probe body helper total "helper calls"
    { "$objdump" -dr --no-show-raw-insn "$rlib"; "$objdump" -dr --no-show-raw-insn "$builtins"; } 2>/dev/null |
    awk -v probes="$probes" -v filt="$filt" '
        # One table row per function: instruction count and callees.
        /^[0-9a-f]+ <.*>:$/ {
            name = substr($2, 2, length($2) - 3)
            if (!(name in insns)) { insns[name] = 0; cur = name } else { cur = "" }
            next
        }
        /R_ARM_THM_CALL|R_ARM_THM_JUMP24|R_ARM_THM_JUMP19|R_ARM_CALL|R_ARM_JUMP24/ {
            if (cur != "") { c = $NF; sub(/^\.text\./, "", c); calls[cur] = calls[cur] " " c }
            next
        }
        /R_ARM_/ { next }
        /^ *[0-9a-f]+:[ \t]/ {
            if (cur != "" && $0 !~ /\.(word|short|byte|long)/) insns[cur]++
        }
        function is_helper(f) { return f !~ /^_ZN/ }
        # Static size of a helper with everything it calls.
        function hsize(f,    n, i, parts, s) {
            if (f in hmemo) return hmemo[f]
            hmemo[f] = 0                      # guards against cycles
            s = (f in insns) ? insns[f] : 0
            n = split(calls[f], parts, " ")
            for (i = 1; i <= n; i++) if (parts[i] != f) s += hsize(parts[i])
            hmemo[f] = s
            return s
        }
        # Expand crate-internal callees per call site; collect helpers.
        function expand(f, depth,    n, i, parts, c) {
            body += insns[f]
            n = split(calls[f], parts, " ")
            for (i = 1; i <= n; i++) {
                c = parts[i]
                if (is_helper(c) || !(c in insns) || depth > 20) { hcalls[c]++; if (!(c in order)) { order[c] = ++norder; names[norder] = c } }
                else expand(c, depth + 1)
            }
        }
        function pretty(f,    cmd, out) {
            if (f !~ /^_ZN/) return f
            cmd = filt " " f; cmd | getline out; close(cmd)
            sub(/::h[0-9a-f]+$/, "", out)
            return out
        }
        END {
            np = split(probes, plist, " ")
            for (p = 1; p <= np; p++) {
                root = ""
                for (f in insns) if (f ~ ("5probe" length(plist[p]) plist[p] "17h")) root = f
                if (root == "") { printf "%-16s (not found)\n", plist[p]; continue }
                body = 0; delete hcalls; delete order; norder = 0
                expand(root, 0)
                helper = 0; list = ""
                for (k = 1; k <= norder; k++) {
                    c = names[k]; helper += hcalls[c] * hsize(c)
                    list = list sprintf(" %s x%d (%d)", pretty(c), hcalls[c], hsize(c))
                }
                printf "%-16s %6d %7d %7d  %s\n", plist[p], body, helper, body + helper, list
            }
        }'
    echo
done
