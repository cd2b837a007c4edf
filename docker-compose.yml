# auxrl on one host: PostgreSQL <- MLflow server (artifacts served by the server) <- Ray head +
# N Ray workers. The same services, with the same commands, run as plain processes on loopback
# with `scripts/local-cluster up` (tests/test_compose.py checks that the two agree).
#
#   scripts/local-cluster secrets        # once: generates cluster.local.env (Ray token, MLflow admin)
#   docker compose up -d --scale ray-worker=2
#   docker compose exec ray-head auxrl submit experiments/smoke.yaml \
#       --address ray-head:6379 --tracking-uri http://mlflow:5000
#   MLflow UI: http://127.0.0.1:5000   Ray dashboard: http://127.0.0.1:8265
#   docker compose down                 # add -v to delete the runs (volumes)
#
# Credentials: cluster.env holds DEV-ONLY PostgreSQL defaults (public, committed); cluster.local.env
# (git-ignored, required) is read after it and holds the secrets no one may commit: RAY_AUTH_TOKEN
# (Ray's token authentication: head, workers and the driver share it) and the MLflow basic-auth
# admin (MLFLOW_TRACKING_USERNAME / MLFLOW_TRACKING_PASSWORD, which the driver sends) with the
# app's MLFLOW_FLASK_SERVER_SECRET_KEY. Published ports are bound to 127.0.0.1 unless
# AUXRL_BIND_ADDRESS says otherwise (read the README's security notes first).
name: auxrl

x-auxrl: &auxrl
  build: .
  image: auxrl:latest
  env_file:
    - path: cluster.env
      required: true
    - path: cluster.local.env
      required: true  # the secrets: `scripts/local-cluster secrets` writes it

x-ray-node: &ray-node
  <<: *auxrl
  shm_size: 2gb  # Ray's object store lives in /dev/shm
  environment:
    MLFLOW_TRACKING_URI: http://mlflow:5000
    RAY_AUTH_MODE: token  # the token itself is RAY_AUTH_TOKEN from cluster.local.env
    AUXRL_STORAGE_PATH: /shared/ray_results  # Tune's storage_path: the same volume on every node
  volumes:
    - shared:/shared
    - ./experiments:/opt/auxrl/experiments:ro  # spec files, editable without a rebuild

services:
  postgres:
    image: postgres:15  # the major version scripts/local-cluster runs on Debian 12
    env_file:
      - path: cluster.env
        required: true
      - path: cluster.local.env
        required: false
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U $${POSTGRES_USER} -d $${POSTGRES_DB}"]
      interval: 5s
      timeout: 5s
      retries: 20
    restart: unless-stopped
    # not published: only the MLflow server talks to it

  mlflow:
    <<: *auxrl
    command: ["sh", "-c", "export MLFLOW_AUTH_ADMIN_USERNAME=$${MLFLOW_TRACKING_USERNAME} MLFLOW_AUTH_ADMIN_PASSWORD=$${MLFLOW_TRACKING_PASSWORD} && exec mlflow server --app-name basic-auth --backend-store-uri postgresql://$${POSTGRES_USER}:$${POSTGRES_PASSWORD}@postgres:5432/$${POSTGRES_DB} --artifacts-destination /mlartifacts --serve-artifacts --host 0.0.0.0 --port 5000 --workers 2 --allowed-hosts $${MLFLOW_ALLOWED_HOSTS}"]
    environment:
      # Host headers the server accepts (DNS-rebinding protection): its compose name and localhost.
      MLFLOW_ALLOWED_HOSTS: "mlflow,mlflow:5000,localhost,localhost:5000,127.0.0.1,127.0.0.1:5000"
      # The basic-auth app: its user store on a volume; the admin is created at the first start
      # from the credentials above (changing them later needs MLflow's update-password API).
      MLFLOW_AUTH_CONFIG_PATH: /opt/auxrl/mlflow-auth.ini
    volumes:
      - mlartifacts:/mlartifacts
      - mlflow-auth:/mlflow-auth
      - ./mlflow-auth.ini:/opt/auxrl/mlflow-auth.ini:ro
    ports:
      - "${AUXRL_BIND_ADDRESS:-127.0.0.1}:5000:5000"
    depends_on:
      postgres:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://localhost:5000/health')"]
      interval: 10s
      timeout: 5s
      retries: 30
    restart: unless-stopped

  ray-head:
    <<: *ray-node
    command: ["ray", "start", "--head", "--port", "6379", "--dashboard-host", "0.0.0.0", "--dashboard-port", "8265", "--num-cpus", "${RAY_HEAD_CPUS:-1}", "--disable-usage-stats", "--block"]
    ports:
      - "${AUXRL_BIND_ADDRESS:-127.0.0.1}:6379:6379"  # GCS (ray status, drivers on this host)
      - "${AUXRL_BIND_ADDRESS:-127.0.0.1}:8265:8265"  # dashboard and job submission
    depends_on:
      mlflow:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://localhost:8265/api/gcs_healthz')"]
      interval: 10s
      timeout: 5s
      retries: 30
    restart: unless-stopped

  ray-worker:
    # Scalable: docker compose up -d --scale ray-worker=N (no container name, no published port).
    <<: *ray-node
    command: ["ray", "start", "--address", "ray-head:6379", "--num-cpus", "${RAY_WORKER_CPUS:-2}", "--disable-usage-stats", "--block"]
    depends_on:
      ray-head:
        condition: service_healthy
    restart: unless-stopped  # a worker that dies rejoins; its trial resumes from its checkpoint

volumes:
  pgdata:
  mlartifacts:
  mlflow-auth:
  shared:
