# Ray Serve config of the grasp-scoring service (deploy/README.md).
#   a cluster:  RAY_ADDRESS=http://<head>:8265 serve deploy deploy/serve.yaml
#   one machine: serve run deploy/serve.yaml      (starts a local Ray when none is running)
# Every node needs the code: `pip install '.[scale]'` in its image (or a runtime_env working_dir).
proxy_location: EveryNode          # an HTTP proxy per node: point the cells' load balancer at all nodes
http_options:
  host: 0.0.0.0
  port: 8000
  request_timeout_s: 330           # > the SDK's 300 s read timeout: the server never cuts a call the client still waits for
applications:
  - name: equigq
    route_prefix: /
    import_path: service.serve_app:build
    args: {}                       # Settings overrides, e.g. {max_crops: 16}; the env_vars below are the same settings
    runtime_env:
      env_vars:
        EQUIGQ_SESSION_STORE: redis://redis.equigq.internal:6379/0   # one Redis every replica reaches
        EQUIGQ_TORCH_THREADS: "1"  # = num_cpus: one inference thread per replica, no oversubscription
        EQUIGQ_SESSION_CACHE_MB: "64"
        EQUIGQ_LOG_LEVEL: info
        # EQUIGQ_WEIGHTS: /models/equigqnet.pt   # the same checkpoint on every node
        # EQUIGQ_API_KEYS: ...                   # a secret: set it in the node's environment instead
    deployments:
      - name: equigq
        num_replicas: 2            # or autoscaling_config: {min_replicas: 2, max_replicas: 16, target_ongoing_requests: 8}
        max_ongoing_requests: 64
        ray_actor_options:
          num_cpus: 1
          # num_gpus: 1            # one replica per GPU: its inference thread owns the device
