# drivecast under Docker Compose.
#
#   docker-compose run --rm etl                  # the ETL on ./data/input -> ./data/store
#   docker-compose up -d serve                   # the champion over HTTP on port 8000
#   docker-compose up -d scheduler               # retraining: nightly and on new tars
#   docker-compose --profile flink up -d jobmanager taskmanager beam-worker jobserver
#   docker-compose --profile flink run --rm etl-flink   # the same pipeline on the Flink cluster
#
# The Flink path: etl-flink submits the Beam pipeline to Beam's Flink job server, which runs it
# on the jobmanager/taskmanager cluster; the task manager hands the Python stages to the SDK
# worker pool `beam-worker` (our image, sharing the task manager's network, hence
# localhost:50000), which reads and writes ./data like the local etl does. Use
# --environment_type=DOCKER instead only where task managers can start containers themselves.

x-drivecast: &drivecast
  build: .
  image: drivecast:latest
  volumes:
    - ./data:/data

services:
  etl:
    <<: *drivecast
    command: ["drivecast", "etl", "--input", "/data/input", "--store", "/data/store"]

  serve:
    <<: *drivecast
    command: ["drivecast", "serve", "--store", "/data/store", "--models", "/data/models",
              "--model", "champion", "--host", "0.0.0.0", "--port", "8000"]
    ports:
      - "8000:8000"
    restart: unless-stopped
    healthcheck:
      # ready = a model is loaded (503 before the first promotion)
      test: ["CMD", "python", "-c",
             "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz')"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 60s

  # Retraining: a cycle at 03:00 UTC and whenever new tars appear in ./data/input (checked
  # every 5 minutes); promotions move the champion alias that `serve` follows.
  scheduler:
    <<: *drivecast
    command: ["drivecast", "schedule", "--input", "/data/input", "--store", "/data/store",
              "--models", "/data/models", "--cron", "0 3 * * *", "--on-new-data",
              "--poll", "300"]
    restart: unless-stopped
    stop_signal: SIGTERM
    stop_grace_period: 10m  # SIGTERM ends the running cycle at its next step

  etl-flink:
    <<: *drivecast
    profiles: ["flink"]
    depends_on: [jobserver, beam-worker]
    command:
      - drivecast
      - etl
      - --input
      - /data/input
      - --store
      - /data/store
      - --runner=PortableRunner
      - --job_endpoint=jobserver:8099
      - --artifact_endpoint=jobserver:8098
      - --environment_type=EXTERNAL
      - --environment_config=localhost:50000

  jobmanager:
    image: flink:1.19
    profiles: ["flink"]
    command: jobmanager
    ports:
      - "8081:8081"  # Flink web UI
    environment:
      FLINK_PROPERTIES: |
        jobmanager.rpc.address: jobmanager

  taskmanager:
    image: flink:1.19
    profiles: ["flink"]
    command: taskmanager
    depends_on: [jobmanager]
    volumes:
      - beam-artifacts:/tmp/beam-artifact-staging
    environment:
      FLINK_PROPERTIES: |
        jobmanager.rpc.address: jobmanager
        taskmanager.numberOfTaskSlots: 2

  beam-worker:
    <<: *drivecast
    profiles: ["flink"]
    network_mode: "service:taskmanager"
    depends_on: [taskmanager]
    command: ["python", "-m", "apache_beam.runners.worker.worker_pool_main",
              "--service_port=50000"]

  jobserver:
    image: apache/beam_flink1.19_job_server:2.78.0
    profiles: ["flink"]
    depends_on: [jobmanager]
    command:
      - --flink-master=jobmanager:8081
      - --job-host=0.0.0.0
      - --artifacts-dir=/tmp/beam-artifact-staging
    volumes:
      - beam-artifacts:/tmp/beam-artifact-staging

volumes:
  beam-artifacts:
