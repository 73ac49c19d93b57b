//! The console leaves the terminal as it found it when the user presses
//! Ctrl-C (raw mode turns it into a key, not SIGINT) and when it gets
//! SIGTERM: run in a real pseudo-terminal (util-linux `script`, part of
//! every Debian), the output must enter the alternate screen and leave it
//! again (`ESC [ ? 1049 h` … `ESC [ ? 1049 l`), with exit status 0.

use std::io::{Read, Write};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

const ENTER_ALTERNATE: &[u8] = b"\x1b[?1049h";
const LEAVE_ALTERNATE: &[u8] = b"\x1b[?1049l";

fn find(haystack: &[u8], needle: &[u8]) -> Option<usize> {
    haystack.windows(needle.len()).position(|w| w == needle)
}

/// `sqdm console --emulated` under `script`, its output collected.
fn console_in_a_pty() -> (Child, Arc<Mutex<Vec<u8>>>) {
    let exe = env!("CARGO_BIN_EXE_sqdm");
    let mut child = Command::new("script")
        .args([
            "-qfec",
            &format!("exec {exe} console --emulated"),
            "/dev/null",
        ])
        .env("TERM", "xterm")
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("util-linux `script` runs the console in a pseudo-terminal");
    let out = Arc::new(Mutex::new(Vec::new()));
    let sink = Arc::clone(&out);
    let mut stdout = child.stdout.take().unwrap();
    std::thread::spawn(move || {
        let mut buf = [0u8; 4096];
        while let Ok(n) = stdout.read(&mut buf) {
            if n == 0 {
                break;
            }
            sink.lock().unwrap().extend_from_slice(&buf[..n]);
        }
    });
    (child, out)
}

/// The pid of a process whose parent is `parent`, from /proc.
fn child_of(parent: u32) -> Option<u32> {
    std::fs::read_dir("/proc")
        .ok()?
        .flatten()
        .find_map(|entry| {
            let pid: u32 = entry.file_name().to_str()?.parse().ok()?;
            let stat = std::fs::read_to_string(entry.path().join("stat")).ok()?;
            // "pid (comm) state ppid …": the command may hold spaces, so split
            // after its closing parenthesis.
            let ppid: u32 = stat[stat.rfind(')')? + 1..]
                .split_whitespace()
                .nth(1)?
                .parse()
                .ok()?;
            (ppid == parent).then_some(pid)
        })
}

fn wait_for(out: &Mutex<Vec<u8>>, needle: &[u8], what: &str) {
    let t0 = Instant::now();
    while find(&out.lock().unwrap(), needle).is_none() {
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "{what}: not seen in 30 s"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn exits_restored(mut child: Child, out: &Mutex<Vec<u8>>) {
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if t0.elapsed() > Duration::from_secs(20) {
            let _ = child.kill();
            panic!("the console did not exit within 20 s");
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(status.success(), "exit status {status}");
    // The output reader may still be draining the pty.
    std::thread::sleep(Duration::from_millis(200));
    let bytes = out.lock().unwrap().clone();
    let entered = find(&bytes, ENTER_ALTERNATE).unwrap();
    let left = bytes[entered..]
        .windows(LEAVE_ALTERNATE.len())
        .position(|w| w == LEAVE_ALTERNATE);
    assert!(left.is_some(), "the alternate screen was never left");
}

#[test]
fn ctrl_c_ends_the_console_and_restores_the_terminal() {
    let (mut child, out) = console_in_a_pty();
    wait_for(&out, ENTER_ALTERNATE, "the console's alternate screen");
    std::thread::sleep(Duration::from_millis(300));
    let mut stdin = child.stdin.take().unwrap();
    stdin.write_all(b"\x03").unwrap();
    stdin.flush().unwrap();
    exits_restored(child, &out);
    drop(stdin);
}

#[test]
fn sigterm_ends_the_console_and_restores_the_terminal() {
    let (child, out) = console_in_a_pty();
    wait_for(&out, ENTER_ALTERNATE, "the console's alternate screen");
    // `script` runs the console as its only child (`exec`); signalled with
    // the shell's own `kill` (no procps needed).
    let pid = child_of(child.id()).expect("no console process under script");
    let kill = Command::new("sh")
        .args(["-c", &format!("kill -TERM {pid}")])
        .status()
        .unwrap();
    assert!(kill.success());
    exits_restored(child, &out);
}
