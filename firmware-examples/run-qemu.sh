#!/usr/bin/env bash
# Build (release) and run the QEMU firmware, check the results.
#   ./run-qemu.sh [an386|an385|pil|all]  (default: all)
# Per board:
#   1. cargo build --release             -> flash/RAM sizes via llvm-size
#   2. run on QEMU                        -> must PASS (exit 0): the emulated raster
#                                            scan's image is within the self-check bounds
#      (the tracker's own feedforward, the multi-line predictor: its pass turn within
#      the sample period; the an385 spreads it, 16 bins per sample)
#   2b. --features previous-pass-feedforward -> must PASS: the previous pass as the
#                                            feedforward (the tracker's default before
#                                            the predictor; figures comparable with it)
#   3. --features broken-params           -> must FAIL (exit 1): the tracker's PLL model
#                                            40x too slow, the loop is unstable, loses the
#                                            dip, the image check fails
#   4. --features broken-sign             -> must FAIL (exit 1): operating point on the
#                                            outer slope, rejected by TwoDof::new, a failed
#                                            run (no panic)
#   5. --features force-panic             -> must FAIL (exit 1) with the panic text:
#                                            a panic ends the run, it does not hang
#   6. --features force-hang              -> must be detected as a hang (timeout 5 s,
#                                            exit 124): the script cannot wait forever
# A hang (timeout, exit 124) is an error everywhere except in step 6.
# `pil` (also part of `all`): builds both processor-in-the-loop images, qemu-mps2-an386-pil (f32 on
# the Cortex-M4F) and qemu-mps2-an385-pil (fixed point, ARMv6-M code on mps2-an385), and runs the
# root workspace's test (tests/tests/pil.rs, `cargo test --profile ci -p sqdm-tests --test pil`,
# SQDM_PIL_ELF and SQDM_PIL_FX_ELF set): a 20x20 px scan with the controller on QEMU, the plant on
# the host, every sample over the emulated UART, must equal the simulator's run of the same scan to
# the bit (0 differing samples and map pixels, the same start bias), for both images, and the same
# for a 12x12 px interleaved scan of both dips; prints the comparisons and the UART throughput.
# Exit status: 0 iff every expectation held.
# Env: QEMU_TIMEOUT (s, default 120, per QEMU run); PIL_TIMEOUT (s, default 1800: the PIL
# step's cargo test, including its first build of the root workspace); FW_NO_INSTALL=1 to
# never install tools (otherwise missing rustup targets/llvm-tools, defmt-print and, as
# root, Debian's qemu-system-arm are installed).
set -uo pipefail
here=$(cd "$(dirname "$0")" && pwd)
which=${1:-all}
pil=0
case $which in
  an386) boards=(an386) ;;
  an385) boards=(an385) ;;
  pil) boards=() pil=1 ;;
  all) boards=(an386 an385) pil=1 ;;
  *) echo "usage: $0 [an386|an385|pil|all]" >&2; exit 2 ;;
esac

declare -A target=([an386]=thumbv7em-none-eabihf [an385]=thumbv6m-none-eabi)
# The firmware builds go to this workspace's own target/ (where the ELF paths
# below point), whatever CARGO_TARGET_DIR the caller uses for the root
# workspace; the PIL step's host test gets the caller's back.
root_target_dir=${CARGO_TARGET_DIR:-}
export CARGO_TARGET_DIR="$here/target"

# ---- tools ------------------------------------------------------------------
install_ok() { [ "${FW_NO_INSTALL:-0}" != 1 ]; }
need_targets=()
if [ $pil = 1 ]; then
  for t in thumbv7em-none-eabihf thumbv6m-none-eabi; do
    rustup target list --installed 2>/dev/null | grep -qx "$t" || need_targets+=("$t")
  done
fi
for b in "${boards[@]}"; do
  rustup target list --installed 2>/dev/null | grep -qx "${target[$b]}" || need_targets+=("${target[$b]}")
done
if [ ${#need_targets[@]} -gt 0 ] && install_ok; then rustup target add "${need_targets[@]}"; fi
sysroot_bin="$(rustc --print sysroot)/lib/rustlib/$(rustc -vV | sed -n 's/^host: //p')/bin"
if [ ! -x "$sysroot_bin/llvm-size" ] && install_ok; then rustup component add llvm-tools; fi
LLVM_SIZE="$sysroot_bin/llvm-size"
if ! command -v defmt-print >/dev/null && install_ok; then
  echo "== installing defmt-print (host decoder for defmt frames; takes a few minutes)"
  cargo install defmt-print --locked --version '^1' -j "$(nproc)"
fi
if ! command -v qemu-system-arm >/dev/null && install_ok && [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
  echo "== installing Debian package qemu-system-arm"
  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq qemu-system-arm) >/dev/null
fi
command -v qemu-system-arm >/dev/null || { echo "qemu-system-arm missing (apt-get install qemu-system-arm)" >&2; exit 127; }
command -v defmt-print >/dev/null || echo "warning: defmt-print missing: logs will be shown as raw strings" >&2
echo "== $(qemu-system-arm --version | head -n 1); $(defmt-print --version 2>/dev/null || echo 'no defmt-print')"

# ---- runs -------------------------------------------------------------------
results=()
fails=0
record() { # name expected got detail
  local verdict=ok
  [ "$2" = "$3" ] || { verdict=MISMATCH; fails=$((fails + 1)); }
  results+=("$(printf '%-42s expect %-4s got %-4s %-8s %s' "$1" "$2" "$3" "$verdict" "$4")")
}
exit_name() { case $1 in 0) echo pass ;; 1) echo fail ;; 124) echo hang ;; *) echo "rc$1" ;; esac; }

# Berkeley: text = code + rodata + vectors (flash), data = initialised RAM
# (flash copy + RAM), bss = zeroed RAM. Stack (from the top of RAM) not included.
size_line() { # name elf
  local text data bss _
  read -r text data bss _ < <("$LLVM_SIZE" "$2" | awk 'NR==2')
  echo "SIZE $1: flash = $((text + data)) B (text $text + data $data), static RAM = $((data + bss)) B (data $data + bss $bss)"
}

run_variant() { # board features expect(pass|fail|hang) [must-contain] [timeout]
  local b=$1 feat=$2 expect=$3 must=${4:-} tmo=${5:-${QEMU_TIMEOUT:-120}}
  local crate="$here/qemu-mps2-$b" name="qemu-mps2-$b${feat:+ --features $feat}"
  local elf="$here/target/${target[$b]}/release/qemu-mps2-$b"
  echo
  echo "==== $name (expect $expect)"
  if ! (cd "$crate" && cargo build --release --quiet ${feat:+--features "$feat"}); then
    record "$name" "$expect" build "cargo build failed"; return
  fi
  if [ -z "$feat" ]; then
    echo "-- size ($LLVM_SIZE):"
    "$LLVM_SIZE" "$elf"
    size_line "qemu-mps2-$b" "$elf"
  fi
  local out rc
  out=$(cd "$crate" && QEMU_TIMEOUT=$tmo "$here/qemu-run.sh" "$b" "$elf" 2>&1)
  rc=$?
  printf '%s\n' "$out"
  local got; got=$(exit_name $rc)
  local detail=""
  if [ -n "$must" ]; then
    if grep -qF -- "$must" <<<"$out"; then detail="output has '$must'"; else detail="output LACKS '$must'"; got="$got-no-msg"; fi
  fi
  record "$name" "$expect" "$got" "$detail"
}

for b in "${boards[@]}"; do
  run_variant "$b" "" pass "SELF-CHECK PASS"
  run_variant "$b" previous-pass-feedforward pass "SELF-CHECK PASS"
  run_variant "$b" broken-params fail "vb_rms: true"
  run_variant "$b" broken-sign fail "controller parameters rejected"
  run_variant "$b" force-panic fail "deliberate panic"
  run_variant "$b" force-hang hang "QEMU HUNG" 5
done
# Leave the nominal ELFs in target/ (the feature runs overwrote them).
for b in "${boards[@]}"; do (cd "$here/qemu-mps2-$b" && cargo build --release --quiet); done

# Processor in the loop: the firmware here, the host test in the root workspace.
declare -A pil_target=([an386]=thumbv7em-none-eabihf [an385]=thumbv6m-none-eabi)
run_pil() {
  local name="pil: an386-pil (f32) + an385-pil (fx) vs simulator"
  local b elf
  declare -A pil_elf
  echo
  echo "==== $name (expect pass)"
  for b in an386 an385; do
    elf="$here/target/${pil_target[$b]}/release/qemu-mps2-$b-pil"
    pil_elf[$b]=$elf
    if ! (cd "$here/qemu-mps2-$b-pil" && cargo build --release --quiet); then
      record "$name" pass build "cargo build of qemu-mps2-$b-pil failed"; return
    fi
    echo "-- size ($LLVM_SIZE):"
    "$LLVM_SIZE" "$elf"
    size_line "qemu-mps2-$b-pil" "$elf"
  done
  local out rc
  out=$(cd "$here/.." && CARGO_TARGET_DIR="${root_target_dir:-$here/../target}" \
        SQDM_PIL_ELF="${pil_elf[an386]}" SQDM_PIL_FX_ELF="${pil_elf[an385]}" \
        timeout -k 5 "${PIL_TIMEOUT:-1800}" cargo test --profile ci -p sqdm-tests --test pil -- --nocapture 2>&1)
  rc=$?
  printf '%s\n' "$out" | grep -vE '^\s*(Compiling|Finished|Running)' || true
  local got; got=$(exit_name $rc)
  # Both images must have run, one dip and both interleaved (a test whose
  # ELF variable is unset is skipped).
  local n detail
  n=$(grep -cF -- "PIL vs simulator: max |ΔVb|" <<<"$out")
  if [ "$n" = 4 ] && grep -qF -- "(f32), law" <<<"$out" && grep -qF -- "(fx), law" <<<"$out" \
     && [ "$(grep -cF -- "on both dips, interleaved" <<<"$out")" = 2 ]; then
    detail="both images compared: $(grep -oE '[0-9]+ of [0-9]+ samples differ' <<<"$out" | paste -sd ',' -)"
  else
    detail="output LACKS the f32 and fx comparisons, one dip and interleaved ($n of 4 found)"; got="$got-no-msg"
  fi
  record "$name" pass "$got" "$detail"
}
[ $pil = 1 ] && run_pil

echo
echo "==== summary"
printf '%s\n' "${results[@]}"
if [ $fails -ne 0 ]; then echo "run-qemu.sh: $fails expectation(s) not met"; exit 1; fi
echo "run-qemu.sh: all expectations met"
