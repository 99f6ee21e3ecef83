//! `learner serve`: the engine of local mode behind gRPC (`dialnav.v1`).
//! Actors join, follow the weights stream and push trajectory chunks; the
//! engine trains on batches of `ppo.num_envs` environments gathered from
//! them. A bounded queue between the service and the engine makes a slow
//! learner slow its actors down (the push call waits), so memory stays
//! bounded.
//!
//! Sync mode: the batch's `num_envs` environments are env slots
//! ([`slots`]) that actors hold in groups; for each policy version the
//! intake takes exactly one chunk per group, and the batch is the groups'
//! chunks in slot order. Async mode: chunks up to `max_policy_lag` versions
//! old are accepted, and the update corrects for their lag (by default
//! V-trace with the decoupled PPO ratio: `PpoConfig::resolve_for`).
//!
//! - [`service`]: the tonic handlers;
//! - [`intake`]: accept / stale / refuse, as a pure decision;
//! - [`transport`]: the engine's side (publish, gather batches);
//! - [`hub`]: the state the handlers and the transport share;
//! - [`options`]: `ServeOptions`, validated;
//! - [`metrics`]: the learner's Prometheus metrics;
//! - [`ingest_only`]: `--ingest-only`, the ingest benchmark's engine;
//! - [`slots`]: sync mode's env slots (who holds which, what delivered);
//! - [`limits`]: the connection cap and the handshake timeout;
//! - this module: the lifecycle — tasks and shutdown.
//!
//! Tasks: the gRPC server and the metrics server run on the runtime, the
//! engine on its own thread (it owns the model); [`serve`] awaits all three.

mod hub;
mod ingest_only;
mod intake;
pub mod limits;
pub mod metrics;
pub mod options;
mod service;
pub mod slots;
mod transport;

use std::future::Future;
use std::sync::Arc;
use std::time::Duration;

use dialnav_common::env::input::RunShape;
use dialnav_proto::MAX_MESSAGE_BYTES;
use dialnav_proto::auth::require_bearer;
use dialnav_proto::metrics_http::Watchdog;
use dialnav_proto::pb::learner_server::LearnerServer;
use dialnav_proto::weights::run_complete_marker;
use tokio::sync::watch;
use tonic::service::Interceptor;
use tonic::service::interceptor::InterceptedService;

use crate::net::{self, Listeners, until_true};
use crate::run::engine::{EngineHooks, EngineObserver, RunOptions, run_engine};
use crate::run::error::LearnerError;
use crate::run::run_dir::Summary;
use crate::serve::hub::{Hub, Published};
use crate::serve::metrics::LearnerMetrics;
use crate::serve::options::{ServeOptions, WhenDone};
use crate::serve::service::Service;
use crate::serve::transport::GrpcTransport;
use crate::train::config::RunConfig;

pub use crate::serve::hub::MAX_ACTOR_ENVS;

/// Trains `config` behind gRPC on `listeners` until `total_steps` or until
/// `shutdown` completes (then: final checkpoint, streams ended, return within
/// `shutdown_grace`). Writes the same run directory as local mode.
pub async fn serve(
    listeners: Listeners,
    config: RunConfig,
    opts: RunOptions,
    options: ServeOptions,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<Summary, LearnerError> {
    let sim = opts.sim(&config)?;
    let shape = RunShape::new(config.train.method.input_kind(), &sim);
    let metrics = Arc::new(LearnerMetrics::new());
    metrics.checkpoint_interval.set(options.checkpoint_seconds);
    if let Some(last) = &opts.resume {
        // The counters continue from the checkpoint from the first scrape on.
        let state = last.read_state()?;
        metrics.started(
            state.env_steps,
            dialnav_common::agent::rollout::PolicyVersion(state.updates),
        );
        if let Some(at) = last.written_at() {
            metrics.checkpoint_written(at);
        }
    }
    let (hub, queue_rx) = Hub::new(&config, &opts, &options, shape, metrics.clone());

    let (health, health_service) = net::health_serving::<LearnerServer<Service>>().await;
    let mut bearer = require_bearer(options.token.clone());
    let learner_service = InterceptedService::new(
        LearnerServer::new(Service { hub: hub.clone() })
            .max_decoding_message_size(options.max_message_bytes)
            .max_encoding_message_size(MAX_MESSAGE_BYTES),
        move |req| bearer.call(limits::mark_requested(req)?),
    );
    let health_service = InterceptedService::new(health_service, limits::mark_requested);
    let incoming = limits::incoming(
        listeners.grpc,
        limits::ConnectionLimits {
            max_connections: options.max_connections,
            handshake_timeout: options.handshake_timeout,
        },
        metrics.clone(),
    );
    let builder = net::server_builder(options.tls.as_ref())?;
    let grpc = tokio::spawn(
        // Memory stays bounded: at most max_connections connections of at
        // most max_streams_per_connection calls, each holding at most one
        // decoded frame (max_message_bytes), besides the queue's
        // queue_chunks chunks.
        builder
            .max_concurrent_streams(Some(options.max_streams_per_connection))
            .concurrency_limit_per_connection(options.max_streams_per_connection as usize)
            .http2_keepalive_interval(Some(Duration::from_secs(10)))
            .http2_keepalive_timeout(Some(Duration::from_secs(10)))
            .add_service(health_service)
            .add_service(learner_service)
            .serve_with_incoming_shutdown(incoming, until_true(hub.server_stop.subscribe())),
    );
    let metrics_task = net::spawn_metrics(
        listeners.metrics,
        metrics.registry.clone(),
        Some(hub.watchdog.clone()),
        hub.server_stop.subscribe(),
    );
    let (engine_done, engine_done_rx) = watch::channel(false);
    let monitor = tokio::spawn(follow_the_engine(
        health.clone(),
        hub.watchdog.clone(),
        engine_done_rx,
    ));

    let (done_tx, mut done_rx) = tokio::sync::oneshot::channel();
    let engine = {
        let hub = hub.clone();
        let runtime = tokio::runtime::Handle::current();
        std::thread::spawn(move || {
            let transport = GrpcTransport {
                hub: hub.clone(),
                queue: queue_rx,
                runtime,
                waited_for_actors: false,
                free_since: None,
            };
            let result = if hub.options.ingest_only {
                ingest_only::run(transport, &opts)
            } else {
                let hooks = EngineHooks {
                    observer: &*hub.metrics,
                    checkpoint_seconds: Some(hub.options.checkpoint_seconds),
                };
                run_engine(
                    &hub.config,
                    &opts,
                    sim,
                    "serve",
                    |_| transport,
                    &hooks,
                    &mut std::io::stdout(),
                )
            };
            let _ = done_tx.send(());
            result
        })
    };
    tokio::pin!(shutdown);
    let mut stop_requested = false;
    let stuck = tokio::select! {
        _ = &mut shutdown => {
            stop_requested = true;
            tracing::info!("stop requested: ending the run cooperatively");
            hub.engine_stop.send_replace(true);
            // The engine stops at its next batch boundary (after at most one
            // update or evaluation); never wait without bound.
            tokio::time::timeout(options.engine_stop_grace, &mut done_rx)
                .await
                .is_err()
        }
        _ = &mut done_rx => false,
    };
    if stuck {
        tracing::error!("the engine did not stop within the grace; ending the servers");
        // A stuck engine thread cannot be joined. Its handle is dropped,
        // detaching it: `main` returns this error and the thread dies with
        // the process (it holds nothing the run directory needs: the last
        // checkpoint was written atomically).
        drop(engine);
        engine_done.send_replace(true);
        let _ = monitor.await;
        end_servers(&health, &hub, &options, grpc, metrics_task).await;
        return Err(LearnerError::EngineStuck {
            seconds: options.engine_stop_grace.as_secs(),
        });
    }
    let result = engine.join().unwrap_or(Err(LearnerError::EnginePanicked));
    hub.watchdog.idle();
    engine_done.send_replace(true);
    let _ = monitor.await;
    let finished = result
        .as_ref()
        .is_ok_and(|summary| summary.env_steps >= config.train.total_steps);
    if finished {
        metrics.run_done.set(1);
        // Tell actors the run is over; give their streams a moment to drain.
        hub.weights
            .send_replace(Some(Published::new(run_complete_marker(hub.incarnation))));
        let mut connected = hub.connected.subscribe();
        let _ = tokio::time::timeout(
            options.shutdown_grace.min(Duration::from_secs(2)),
            connected.wait_for(|n| *n == 0),
        )
        .await;
        if options.when_done == WhenDone::Hold && !stop_requested {
            health.set_not_serving::<LearnerServer<Service>>().await;
            tracing::info!("run complete: /metrics and health stay up until the stop signal");
            shutdown.await;
        }
    }
    end_servers(&health, &hub, &options, grpc, metrics_task).await;
    result
}

/// While the engine runs: `dialnav.v1.Learner`'s health NOT_SERVING while
/// the watchdog sees the engine stalled (one update past
/// `--stall-timeout`), SERVING again when it moves on. Ends when the engine
/// does.
async fn follow_the_engine(
    health: tonic_health::server::HealthReporter,
    watchdog: Arc<Watchdog>,
    mut done: watch::Receiver<bool>,
) {
    let mut stalled = false;
    let mut tick = tokio::time::interval(Duration::from_secs(1));
    loop {
        tokio::select! {
            _ = tick.tick() => {}
            _ = done.wait_for(|d| *d) => return,
        }
        match (watchdog.stalled(), stalled) {
            (Some(busy), false) => {
                tracing::error!(
                    busy_seconds = busy.as_secs(),
                    limit_seconds = watchdog.limit().as_secs(),
                    "the engine is stalled: health NOT_SERVING, /healthz 503"
                );
                health.set_not_serving::<LearnerServer<Service>>().await;
                stalled = true;
            }
            (None, true) => {
                tracing::info!("the engine moved on: health SERVING again");
                health.set_serving::<LearnerServer<Service>>().await;
                stalled = false;
            }
            _ => {}
        }
    }
}

/// Marks health NOT_SERVING, tells the servers to stop and awaits them,
/// each for at most `shutdown_grace` (then aborts it): on every way out of
/// [`serve`].
async fn end_servers<M>(
    health: &tonic_health::server::HealthReporter,
    hub: &Hub,
    options: &ServeOptions,
    grpc: tokio::task::JoinHandle<Result<(), tonic::transport::Error>>,
    metrics_task: Option<tokio::task::JoinHandle<M>>,
) {
    health.set_not_serving::<LearnerServer<Service>>().await;
    hub.server_stop.send_replace(true);
    match net::end_within(grpc, options.shutdown_grace).await {
        Some(Ok(Err(e))) => tracing::warn!(error = %e, "gRPC server"),
        Some(_) => {}
        None => tracing::warn!("open streams outlived the shutdown grace; closed them"),
    }
    if let Some(task) = metrics_task {
        let _ = net::end_within(task, options.shutdown_grace).await;
    }
}

#[cfg(test)]
mod tests {
    use std::io::Read as _;
    use std::time::Instant;

    use dialnav_common::env::domain::PAPER_DOMAIN_TOML;
    use tonic::server::NamedService;
    use tonic_health::pb::health_check_response::ServingStatus;
    use tonic_health::pb::{HealthCheckRequest, health_client::HealthClient};

    use super::*;

    /// The status stream of `dialnav.v1.Learner`'s health on `addr`.
    async fn watch_learner_health(
        addr: std::net::SocketAddr,
    ) -> tonic::Streaming<tonic_health::pb::HealthCheckResponse> {
        let channel = tonic::transport::Endpoint::from_shared(format!("http://{addr}"))
            .unwrap()
            .connect()
            .await
            .unwrap();
        let request = HealthCheckRequest {
            service: <LearnerServer<Service> as NamedService>::NAME.to_owned(),
        };
        HealthClient::new(channel)
            .watch(request)
            .await
            .unwrap()
            .into_inner()
    }

    /// `dialnav.v1.Learner`'s health follows the engine's watchdog: SERVING,
    /// NOT_SERVING once an update overruns the stall limit, SERVING again
    /// when the engine moves on.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn health_turns_not_serving_while_the_engine_is_stalled() {
        let (health, service) = tonic_health::server::health_reporter();
        health.set_serving::<LearnerServer<Service>>().await;
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let server = tokio::spawn(
            tonic::transport::Server::builder()
                .add_service(service)
                .serve_with_incoming_shutdown(
                    tokio_stream::wrappers::TcpListenerStream::new(listener),
                    async {
                        let _ = stopped.await;
                    },
                ),
        );
        let watchdog = Arc::new(Watchdog::new(Duration::from_millis(100)));
        let (done, done_rx) = watch::channel(false);
        let monitor = tokio::spawn(follow_the_engine(health.clone(), watchdog.clone(), done_rx));
        let mut statuses = watch_learner_health(addr).await;
        {
            let mut next = async || {
                tokio::time::timeout(Duration::from_secs(10), statuses.message())
                    .await
                    .expect("a status change")
                    .unwrap()
                    .unwrap()
                    .status()
            };
            assert_eq!(next().await, ServingStatus::Serving);
            watchdog.busy(); // an update that will not end in time
            assert_eq!(next().await, ServingStatus::NotServing);
            watchdog.idle(); // it ended after all
            assert_eq!(next().await, ServingStatus::Serving);
        }
        // The server's graceful stop waits for open streams.
        drop(statuses);
        done.send_replace(true);
        monitor.await.unwrap();
        stop.send(()).unwrap();
        server.await.unwrap().unwrap();
    }

    /// An engine that overruns the stop grace (blocked in I/O, as on a hung
    /// disk: its `config.toml` is a FIFO nobody reads) still gets health
    /// NOT_SERVING and both servers ended, within the graces.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn an_engine_past_the_stop_grace_still_ends_health_and_the_servers() {
        let dir = std::env::temp_dir().join(format!("dialnav-serve-stuck-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let fifo = dir.join("config.toml");
        let made = std::process::Command::new("mkfifo").arg(&fifo).status();
        assert!(made.unwrap().success(), "mkfifo");

        let grpc = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let metrics = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let (grpc_addr, metrics_addr) = (grpc.local_addr().unwrap(), metrics.local_addr().unwrap());
        let opts = RunOptions {
            run_dir: dir.clone(),
            resume: None,
            overwrite: true,
            domain_toml: PAPER_DOMAIN_TOML.to_owned(),
            device: tch::Device::Cpu,
            init_from: None,
        };
        let options = ServeOptions {
            engine_stop_grace: Duration::from_millis(300),
            shutdown_grace: Duration::from_secs(1),
            ..ServeOptions::default()
        };
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let task = tokio::spawn(serve(
            Listeners {
                grpc,
                metrics: Some(metrics),
            },
            RunConfig::default(),
            opts,
            options,
            async {
                let _ = stopped.await;
            },
        ));

        let mut statuses = watch_learner_health(grpc_addr).await;
        let first = statuses.message().await.unwrap().unwrap();
        assert_eq!(first.status(), ServingStatus::Serving);
        let watcher = tokio::spawn(async move {
            let mut seen = Vec::new();
            while let Ok(Some(m)) = statuses.message().await {
                seen.push(m.status());
                if m.status() == ServingStatus::NotServing {
                    break;
                }
            }
            seen
        });

        let asked = Instant::now();
        stop.send(()).unwrap();
        let result = tokio::time::timeout(Duration::from_secs(5), task)
            .await
            .expect("serve returns within the graces")
            .unwrap();
        assert!(
            matches!(result, Err(LearnerError::EngineStuck { .. })),
            "{result:?}"
        );
        assert!(asked.elapsed() >= Duration::from_millis(300));
        let seen = tokio::time::timeout(Duration::from_secs(2), watcher)
            .await
            .expect("health says NOT_SERVING")
            .unwrap();
        assert_eq!(seen, vec![ServingStatus::NotServing]);
        for addr in [grpc_addr, metrics_addr] {
            assert!(
                tokio::net::TcpStream::connect(addr).await.is_err(),
                "{addr} still accepts connections"
            );
        }

        // Unblocked, the detached engine sees the stop and ends on its own.
        tokio::task::spawn_blocking(move || {
            let mut text = String::new();
            std::fs::File::open(&fifo)
                .unwrap()
                .read_to_string(&mut text)
                .unwrap();
        })
        .await
        .unwrap();
        let deadline = Instant::now() + Duration::from_secs(5);
        while !dir.join("summary.json").exists() && Instant::now() < deadline {
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        assert!(dir.join("summary.json").exists(), "the engine ended");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
