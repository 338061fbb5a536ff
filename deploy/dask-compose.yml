# A Dask cluster for `auv-sim sweep --cluster`: one scheduler and N workers, all from the
# project's image (the Dockerfile at the repository root installs the package, so the
# workers can import sim.sweep.evaluate_chunk).
#
#   docker compose -f deploy/dask-compose.yml up -d --build --scale worker=8
#   auv-sim sweep examples/sweep_kp_lambda.toml --cluster tcp://127.0.0.1:8786 --out out/kp
#   docker compose -f deploy/dask-compose.yml down
#
# The client (the machine that runs `auv-sim sweep`) needs the same checkout and the same
# Python, dask and distributed versions as the image; see docs/cluster.md.
name: auv-sweep

x-image: &image
  image: auv-console:latest
  build:
    context: ..
    dockerfile: Dockerfile

services:
  scheduler:
    <<: *image
    command: ["dask", "scheduler", "--host", "0.0.0.0", "--port", "8786",
              "--dashboard-address", ":8787"]
    ports:
      - "127.0.0.1:8786:8786"   # the sweep's --cluster address; loopback only on the host
      - "127.0.0.1:8787:8787"   # /health (and the dashboard if bokeh is installed)
    healthcheck:  # the image's own check polls the console's port 8080, which is not used here
      test: ["CMD", "python", "-c",
             "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8787/health', timeout=4)"]
      interval: 10s
      timeout: 5s
      start_period: 10s
      retries: 3

  worker:
    <<: *image
    # one thread per worker: the simulation is pure Python and numpy on small arrays and
    # holds the GIL, so a core runs one worker; scale with --scale worker=N (N = cores)
    command: ["dask", "worker", "tcp://scheduler:8786", "--nthreads", "1"]
    deploy:
      replicas: 2
    depends_on:
      scheduler:
        condition: service_healthy
    healthcheck:
      disable: true
    restart: unless-stopped
