# Ray Serve config of tactile-serve (docs/scale-out.md): `serve deploy docker/ray-serve.yaml` on a running Ray
# cluster whose every node has the project installed (pip install ".[ray]") and mounts the one store at /store.
# docker/compose.ray.yaml starts such a cluster (a head and a worker sharing the store volume) and deploys this.
# `tactile-serve --ray` deploys the same application without this file (service/ray_serve.py, same defaults).
#
# Every node's environment needs RAY_SERVE_HTTP_PROXY_CALLBACK_IMPORT_PATH=service.ray_serve:proxy_middlewares:
# the proxies then close a stream whose replica died with 1012 (service restart) instead of no close frame.
proxy_location: EveryNode # a proxy on each node: point a load balancer at all of them
http_options:
  host: 0.0.0.0
  port: 8000
applications:
  - name: tactile
    route_prefix: /
    import_path: service.ray_serve:build
    # Settings fields (what TACTILE_* sets; a replica reads its own environment for the rest, e.g.
    # TACTILE_API_KEY, which is better kept out of this file).
    args:
      store: /store
      host: 0.0.0.0
      reload_poll_s: 1.0
    deployments:
      - name: tactile
        # An HTTP request counts until answered, a stream socket for its whole life (Ray's default of 5 would cap
        # a replica at five fingertip sockets); the service's own limits shed beyond with 503s that say why.
        max_ongoing_requests: 128
        # For the default CNN: one replica serves ~500-650 frames/s on two cores (two 60 Hz hands, or about four
        # closed-loop clients of 32-frame batches). For ViT-B (~16 frames/s a machine): target_ongoing_requests 1,
        # upscale_delay_s 2, max_replicas = the nodes there are.
        autoscaling_config:
          min_replicas: 1
          max_replicas: 4
          target_ongoing_requests: 4
          upscale_delay_s: 10.0
          downscale_delay_s: 120.0
        health_check_period_s: 2.0
        health_check_timeout_s: 10.0
        graceful_shutdown_timeout_s: 10.0
        ray_actor_options:
          num_cpus: 1
