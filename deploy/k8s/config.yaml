apiVersion: v1
kind: ConfigMap
metadata:
  name: pointmill-config
  namespace: pointmill
data:
  service.toml: |
    host = "0.0.0.0"
    port = 8000
    store = "/var/lib/pointmill/service.sqlite"
    scheduler = "tcp://pointmill-scheduler:8786"
    tokens_file = "/etc/pointmill/tokens/tokens.json"
    input_roots = ["/data"]          # the shared volume: catalogues, LiDAR, job files
    output_roots = ["/data"]         # and the mosaics
    max_attempts = 3
    retry_delay = 2.0

    [[schedules]]
    name = "nightly"
    cron = "0 2 * * *"
    timezone = "UTC"
    job = "/data/jobs/national.toml"
    rescan = ["/data/lidar"]
    incremental = true
    missed = "run_once"
---
# Hashed tokens only (pointmill token NAME --tokens-file tokens.json), e.g.
#   kubectl -n pointmill create secret generic pointmill-tokens --from-file=tokens.json
apiVersion: v1
kind: Secret
metadata:
  name: pointmill-tokens
  namespace: pointmill
type: Opaque
stringData:
  tokens.json: "[]"
