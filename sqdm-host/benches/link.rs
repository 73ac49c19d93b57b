//! Board link throughput and latency on the emulated board over a real
//! pseudo-terminal (`cargo bench -p sqdm-host --bench link`): requests per
//! second, telemetry samples per second, and the worst-case latency the
//! link handling adds to the sample loop. Prints a table and one JSON line.

use std::time::{Duration, Instant};

use sqdm_hal::protocol::Request;
use sqdm_host::link::{Client, EmulatedBoard, EmulatorConfig, Pace, SerialTransport};
use sqdm_host::sim::sample::BuiltIn;

fn board(pace: Pace) -> (EmulatedBoard, Client) {
    let cfg = EmulatorConfig::small(BuiltIn::Island, 20, 2.0, pace).expect("config");
    let mut b = EmulatedBoard::start(cfg).expect("board");
    let path = b.serve_pty().expect("pty");
    let c = Client::connect(Box::new(
        SerialTransport::open(&path, 115_200).expect("open"),
    ))
    .expect("connect");
    (b, c)
}

fn rate(c: &mut Client, r: &Request, n: u32) -> (f64, f64) {
    let t = Instant::now();
    let mut worst = Duration::ZERO;
    for _ in 0..n {
        let s = Instant::now();
        c.request(r).expect("request");
        worst = worst.max(s.elapsed());
    }
    (
        f64::from(n) / t.elapsed().as_secs_f64(),
        worst.as_secs_f64() * 1e6,
    )
}

fn main() {
    // Requests per second (emulated board in real time, Ts = 5 ms).
    let (b, mut c) = board(Pace::RealTime);
    c.arm(Some(b.config().vb0)).expect("arm");
    c.start().expect("start");
    let (ping, ping_worst) = rate(&mut c, &Request::Ping { nonce: 1 }, 5000);
    let (status, status_worst) = rate(&mut c, &Request::Status, 2000);
    let (params, _) = rate(&mut c, &Request::GetParams, 2000);
    let p = c.get_params().expect("params");
    let t = Instant::now();
    for _ in 0..500 {
        c.set_params(p).expect("set");
    }
    let set = 500.0 / t.elapsed().as_secs_f64();

    // Added loop latency: 10 s of real-time loop with and without link load.
    b.reset_timing();
    std::thread::sleep(Duration::from_secs(5));
    let idle = b.timing();
    b.reset_timing();
    c.subscribe(1).expect("subscribe");
    let t = Instant::now();
    let mut requests = 0u64;
    while t.elapsed() < Duration::from_secs(5) {
        c.request(&Request::Status).expect("status");
        c.request(&Request::GetParams).expect("params");
        c.set_params(p).expect("set");
        requests += 3;
        let _ = c.take_telemetry();
    }
    let loaded = b.timing();
    drop(c);
    drop(b);

    // Telemetry samples per second: the loop as fast as possible, every
    // sample subscribed; what arrives at the host, and what the board drops.
    let (b, mut c) = board(Pace::Fast);
    c.arm(Some(b.config().vb0)).expect("arm");
    c.start().expect("start");
    c.subscribe(1).expect("subscribe");
    let _ = c.poll(Duration::from_millis(200));
    let _ = c.take_telemetry();
    let before = c.status().expect("status");
    let t = Instant::now();
    let mut got = 0usize;
    while t.elapsed() < Duration::from_secs(3) {
        c.poll(Duration::from_millis(50)).expect("poll");
        got += c.take_telemetry().0.len();
    }
    let secs = t.elapsed().as_secs_f64();
    let after = c.status().expect("status");
    let ticks = (after.ticks - before.ticks) as f64 / secs;
    let dropped = f64::from(after.telemetry.dropped - before.telemetry.dropped) / secs;
    let telemetry = got as f64 / secs;
    // On a UART: a 12-sample frame is ≈ 450 bytes of 10 bits.
    let frame_bytes = 4.0 + 1.0 + 5.0 + 12.0 * 35.0 + 2.0 + 3.0;
    let uart = |baud: f64| baud / 10.0 / frame_bytes * 12.0;

    println!("board link over a pseudo-terminal (emulated board, Ts = 5 ms)");
    println!("  Ping             {ping:>9.0} requests/s (worst round trip {ping_worst:.0} µs)");
    println!("  Status           {status:>9.0} requests/s (worst round trip {status_worst:.0} µs)");
    println!("  GetParams        {params:>9.0} requests/s");
    println!("  SetParams        {set:>9.0} requests/s (validate + swap)");
    println!(
        "  telemetry        {telemetry:>9.0} samples/s received (loop at {ticks:.0} ticks/s, {dropped:.0}/s dropped by the board)"
    );
    println!(
        "  telemetry cap    {:>9.0} samples/s at 115 200 Bd, {:.0} at 921 600 Bd (≈{frame_bytes:.0} B per 12 samples)",
        uart(115_200.0),
        uart(921_600.0)
    );
    println!(
        "  loop, no link    tick max {:.1} µs, lock wait max {:.1} µs, start late max {:.0} µs ({} ticks)",
        idle.tick_us_max, idle.lock_wait_us_max, idle.late_us_max, idle.ticks
    );
    println!(
        "  loop, link load  tick max {:.1} µs, lock wait max {:.1} µs (mean {:.2}), start late max {:.0} µs ({} ticks, {requests} requests + telemetry every sample)",
        loaded.tick_us_max, loaded.lock_wait_us_max, loaded.lock_wait_us_mean, loaded.late_us_max, loaded.ticks
    );
    println!(
        "{}",
        serde_json::json!({
            "ping_per_s": ping, "status_per_s": status, "get_params_per_s": params, "set_params_per_s": set,
            "telemetry_samples_per_s": telemetry, "fast_ticks_per_s": ticks, "telemetry_dropped_per_s": dropped,
            "idle": idle, "loaded": loaded,
        })
    );
}
