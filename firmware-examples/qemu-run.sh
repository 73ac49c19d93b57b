#!/usr/bin/env bash
# Cargo runner for the QEMU firmware (see */.cargo/config.toml), also usable
# by hand:
#   qemu-run.sh an386|an385 <elf>
# Runs the ELF on QEMU's MPS2 machine with deterministic virtual time,
# captures the semihosting stdout (defmt frames) to <elf>.defmt, decodes it
# with defmt-print, and exits with QEMU's status:
#   0   self-check passed (semihosting EXIT_SUCCESS)
#   1   self-check failed or panic (semihosting EXIT_FAILURE)
#   124 QEMU hung and was killed by `timeout` (QEMU_TIMEOUT, default 120 s)
#   other: QEMU could not start
set -uo pipefail

board=${1:?usage: qemu-run.sh an386|an385 <elf>}
elf=${2:?usage: qemu-run.sh an386|an385 <elf>}
case $board in
  an386) machine=mps2-an386 cpu=cortex-m4 ;;
  an385) machine=mps2-an385 cpu=cortex-m3 ;;
  *) echo "qemu-run.sh: unknown board '$board' (an386|an385)" >&2; exit 2 ;;
esac

if ! command -v qemu-system-arm >/dev/null; then
  echo "qemu-run.sh: qemu-system-arm not found (Debian: apt-get install -y qemu-system-arm)" >&2
  exit 127
fi

raw="$elf.defmt"
cmd=(qemu-system-arm -machine "$machine" -cpu "$cpu" -nographic
     -semihosting-config enable=on,target=native
     -icount shift=4,sleep=off
     -kernel "$elf")
echo "+ timeout -k 5 ${QEMU_TIMEOUT:-120} ${cmd[*]} > $raw" >&2
# -nographic would also put the QEMU monitor on stdio: give it no stdin.
timeout -k 5 "${QEMU_TIMEOUT:-120}" "${cmd[@]}" >"$raw" </dev/null
rc=$?

if command -v defmt-print >/dev/null; then
  defmt-print -e "$elf" <"$raw" || echo "qemu-run.sh: defmt-print failed to decode $raw" >&2
else
  echo "qemu-run.sh: defmt-print not installed (cargo install defmt-print --locked); raw strings:" >&2
  strings -n 6 "$raw" || true
fi

# panic-semihosting writes its message as plain text to the same semihosting
# stdout, after the last defmt frame (frames end in 0x00): show that tail.
last_nul=$(grep -obUaP '\x00' "$raw" 2>/dev/null | tail -n 1 | cut -d: -f1)
tail_text=$(tail -c +"$(( ${last_nul:--1} + 2 ))" "$raw" | tr -d '\000')
if [ -n "$tail_text" ]; then
  printf 'semihosting text: %s\n' "$tail_text"
fi

case $rc in
  0) echo "qemu-run.sh: $board: QEMU exit 0 (self-check PASS)" >&2 ;;
  1) echo "qemu-run.sh: $board: QEMU exit 1 (self-check FAIL or panic)" >&2 ;;
  124) echo "qemu-run.sh: $board: QEMU HUNG, killed after ${QEMU_TIMEOUT:-120} s" >&2 ;;
  *) echo "qemu-run.sh: $board: QEMU exit $rc (did not run to a verdict)" >&2 ;;
esac
exit $rc
