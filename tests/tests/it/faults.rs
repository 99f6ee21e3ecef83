//! Faults a deployment meets, tried on loopback with real processes, each
//! bounded in time: a network partition between an actor and the learner
//! (a proxy in the test that stops forwarding without closing), a learner
//! stopped with SIGSTOP while actors wait, and a flood of idle and
//! trickling connections beside a training actor.

use std::io::{Read, Write};
use std::net::{Shutdown, TcpListener, TcpStream};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crate::support::procs;

use procs::*;

/// Resident memory of a process, from `/proc/PID/status`, in bytes.
fn rss(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let kib: u64 = status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next()?.parse().ok())
        .expect("VmRSS");
    kib * 1024
}

/// Open file descriptors of a process.
fn fds(pid: u32) -> usize {
    std::fs::read_dir(format!("/proc/{pid}/fd"))
        .unwrap()
        .count()
}

/// A TCP proxy to `upstream` that can stop forwarding without closing
/// anything (a partition) and forward again.
struct Proxy {
    addr: String,
    paused: Arc<AtomicBool>,
    stop: Arc<AtomicBool>,
    accept: Option<JoinHandle<()>>,
}

/// Copies `from` to `to` while forwarding; holds still while paused; ends
/// when either side ends or the proxy stops.
fn pipe(mut from: TcpStream, mut to: TcpStream, paused: Arc<AtomicBool>, stop: Arc<AtomicBool>) {
    from.set_read_timeout(Some(Duration::from_millis(50)))
        .unwrap();
    let mut buf = vec![0u8; 64 * 1024];
    while !stop.load(Ordering::Relaxed) {
        if paused.load(Ordering::Relaxed) {
            std::thread::sleep(Duration::from_millis(20));
            continue;
        }
        match from.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => {
                if to.write_all(&buf[..n]).is_err() {
                    break;
                }
            }
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) => {}
            Err(_) => break,
        }
    }
    let _ = to.shutdown(Shutdown::Both);
    let _ = from.shutdown(Shutdown::Both);
}

impl Proxy {
    fn start(upstream: &str) -> Proxy {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        listener.set_nonblocking(true).unwrap();
        let addr = listener.local_addr().unwrap().to_string();
        let (paused, stop) = (
            Arc::new(AtomicBool::new(false)),
            Arc::new(AtomicBool::new(false)),
        );
        let upstream = upstream.to_owned();
        let (p, s) = (paused.clone(), stop.clone());
        let accept = std::thread::spawn(move || {
            let mut pipes = Vec::new();
            while !s.load(Ordering::Relaxed) {
                match listener.accept() {
                    Ok((down, _)) => {
                        down.set_nonblocking(false).unwrap();
                        // A partition: new connections wait, unforwarded.
                        while p.load(Ordering::Relaxed) && !s.load(Ordering::Relaxed) {
                            std::thread::sleep(Duration::from_millis(20));
                        }
                        let Ok(up) = TcpStream::connect(&upstream) else {
                            continue;
                        };
                        for (from, to) in [
                            (down.try_clone().unwrap(), up.try_clone().unwrap()),
                            (up, down),
                        ] {
                            let (p, s) = (p.clone(), s.clone());
                            pipes.push(std::thread::spawn(move || pipe(from, to, p, s)));
                        }
                    }
                    Err(_) => std::thread::sleep(Duration::from_millis(20)),
                }
            }
            for pipe in pipes {
                let _ = pipe.join();
            }
        });
        Proxy {
            addr,
            paused,
            stop,
            accept: Some(accept),
        }
    }

    fn partition(&self, on: bool) {
        self.paused.store(on, Ordering::Relaxed);
    }
}

impl Drop for Proxy {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.accept.take() {
            let _ = t.join();
        }
    }
}

/// A partition that closes nothing: the learner drops the actor within its
/// keepalive bound (10 s interval + 10 s timeout), and when the network
/// heals the same actor process joins again and training goes on.
#[test]
fn a_partitioned_actor_is_dropped_and_rejoins_when_the_network_heals() {
    let _one = serialized();
    let dir = temp_dir("partition");
    let learner = serve(
        &dir,
        &["--total-steps", "100000000"],
        &temp_dir("partition-serve.log"),
    );
    let upstream = learner.grpc.trim_start_matches("http://").to_owned();
    let proxy = Proxy::start(&upstream);
    let actor_log = temp_dir("partition-actor.log");
    let mut a = actor(&format!("http://{}", proxy.addr), &[], &actor_log);
    let m = learner.metrics.clone();
    wait_for(Duration::from_secs(90), "updates through the proxy", || {
        (metric(&m, "dialnav_learner_updates_total")? >= 2.0).then_some(())
    });
    proxy.partition(true);
    let cut = Instant::now();
    wait_for(
        Duration::from_secs(45),
        "the learner to drop the actor",
        || (metric(&m, "dialnav_learner_connected_actors")? == 0.0).then_some(()),
    );
    assert!(
        cut.elapsed() < Duration::from_secs(35),
        "within the keepalive bound: {:?}",
        cut.elapsed()
    );
    let at = metric(&m, "dialnav_learner_updates_total").unwrap();
    proxy.partition(false);
    wait_for(
        Duration::from_secs(90),
        "training after the network healed",
        || {
            let s = scrape(&m)?;
            (s["dialnav_learner_connected_actors"] == 1.0
                && s["dialnav_learner_updates_total"] >= at + 2.0)
                .then_some(())
        },
    );
    assert!(
        a.child.try_wait().unwrap().is_none(),
        "the same actor process"
    );
    let log = std::fs::read_to_string(&actor_log).unwrap();
    assert!(log.contains("reconnecting"), "the actor reconnected: {log}");
    drop(learner);
    let _ = a.wait(Duration::ZERO);
}

/// A learner stopped (SIGSTOP) for 10 s with two actors connected: the
/// actors' memory stays flat while they wait (an actor that queued what it
/// collects would grow by many chunks a second), and once the learner goes on
/// (SIGCONT) so does training, with the same actor processes.
#[test]
fn a_stopped_learner_leaves_its_actors_flat_and_they_go_on_after_it() {
    let _one = serialized();
    let dir = temp_dir("sigstop");
    let learner = serve(
        &dir,
        &["--total-steps", "100000000", "--min-actors", "2"],
        &temp_dir("sigstop-serve.log"),
    );
    let m = learner.metrics.clone();
    let mut actors: Vec<Proc> = (0..2)
        .map(|i| {
            actor(
                &learner.grpc,
                &["--envs", "8"],
                &temp_dir(&format!("sigstop-{i}.log")),
            )
        })
        .collect();
    wait_for(Duration::from_secs(90), "updates", || {
        (metric(&m, "dialnav_learner_updates_total")? >= 2.0).then_some(())
    });
    let pids: Vec<u32> = actors.iter().map(|a| a.child.id()).collect();
    let before: Vec<u64> = pids.iter().map(|&p| rss(p)).collect();
    let at = metric(&m, "dialnav_learner_updates_total").unwrap();
    learner.proc.signal("STOP");
    let mut most = before.clone();
    let until = Instant::now() + Duration::from_secs(10);
    while Instant::now() < until {
        for (i, &p) in pids.iter().enumerate() {
            most[i] = most[i].max(rss(p));
        }
        std::thread::sleep(Duration::from_millis(500));
    }
    learner.proc.signal("CONT");
    for (i, (b, w)) in before.iter().zip(&most).enumerate() {
        assert!(
            *w <= b + b / 5 + 32 * 1024 * 1024,
            "actor {i}: RSS {b} before, {w} at most while the learner was stopped"
        );
    }
    wait_for(Duration::from_secs(120), "training after SIGCONT", || {
        (metric(&m, "dialnav_learner_updates_total")? >= at + 2.0).then_some(())
    });
    for a in &mut actors {
        assert!(
            a.child.try_wait().unwrap().is_none(),
            "the same actor processes"
        );
    }
}

/// 300 idle TCP connections and 50 that send the HTTP/2 preface and then
/// trickle a frame a byte a second, beside an actor that trains: updates
/// keep coming while they hold their connections, the cap turns some away
/// and the handshake timeout closes the tricklers', the learner's memory
/// stays within 100 MiB of where it was, and its file descriptors are back
/// to where they were once the attackers leave. (How fast training goes
/// under attack is a benchmark's question, not this test's.)
#[test]
fn a_flood_of_idle_and_trickling_connections_does_not_stop_training() {
    let _one = serialized();
    let dir = temp_dir("flood");
    let learner = serve(
        &dir,
        &["--total-steps", "100000000"],
        &temp_dir("flood-serve.log"),
    );
    let m = learner.metrics.clone();
    let _a = actor(&learner.grpc, &[], &temp_dir("flood-actor.log"));
    wait_for(Duration::from_secs(90), "updates", || {
        (metric(&m, "dialnav_learner_updates_total")? >= 2.0).then_some(())
    });
    let pid = learner.proc.child.id();
    let (rss0, fds0) = (rss(pid), fds(pid));

    let addr = learner.grpc.trim_start_matches("http://").to_owned();
    let stop = Arc::new(AtomicBool::new(false));
    let mut idle: Vec<TcpStream> = (0..300)
        .filter_map(|_| TcpStream::connect(&addr).ok())
        .collect();
    let tricklers: Vec<JoinHandle<()>> = (0..50)
        .map(|_| {
            let (addr, stop) = (addr.clone(), stop.clone());
            std::thread::spawn(move || {
                let Ok(mut s) = TcpStream::connect(&addr) else {
                    return;
                };
                if s.write_all(b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n").is_err() {
                    return;
                }
                // A HEADERS frame of 200 bytes, one byte a second.
                let mut frame = vec![0, 0, 200, 1, 4, 0, 0, 0, 1];
                frame.extend(std::iter::repeat_n(0u8, 200));
                for b in frame {
                    if stop.load(Ordering::Relaxed) || s.write_all(&[b]).is_err() {
                        return;
                    }
                    std::thread::sleep(Duration::from_secs(1));
                }
            })
        })
        .collect();
    let at = metric(&m, "dialnav_learner_updates_total").unwrap();
    wait_for(Duration::from_secs(120), "updates under attack", || {
        (metric(&m, "dialnav_learner_updates_total")? >= at + 2.0).then_some(())
    });
    // The tricklers' first request never completes: the handshake timeout
    // (10 s by default) closes them while they still trickle.
    wait_for(Duration::from_secs(60), "the handshake timeout", || {
        (metric(&m, "dialnav_learner_limited_total{limit=\"handshake\"}")? >= 1.0).then_some(())
    });
    let rss1 = rss(pid);
    assert!(
        rss1 <= rss0 + 100 * 1024 * 1024,
        "learner RSS {rss0} before, {rss1} under attack"
    );
    assert!(
        metric(&m, "dialnav_learner_limited_total{limit=\"connections\"}").unwrap() >= 1.0,
        "the cap turned some away"
    );
    stop.store(true, Ordering::Relaxed);
    idle.clear();
    for t in tricklers {
        let _ = t.join();
    }
    wait_for(
        Duration::from_secs(30),
        "the learner's fds back to their baseline",
        || (fds(pid) <= fds0 + 2).then_some(()),
    );
}
