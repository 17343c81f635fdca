# The service image (API and worker share it). CPU torch from PyTorch's index: the project's range
# would otherwise pull a CUDA build.
FROM python:3.11-slim
WORKDIR /srv
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
# pg_dump and pg_restore for `irc backup` / `irc restore` (Debian's client, of the compose file's
# PostgreSQL major version or newer: a pg_dump older than its server refuses to run).
RUN apt-get update && apt-get install -y --no-install-recommends postgresql-client \
    && rm -rf /var/lib/apt/lists/*
RUN pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu
COPY pyproject.toml README.md ./
COPY models models
COPY app app
COPY worker worker
COPY migrations migrations
RUN pip install -e . && useradd --create-home irc && mkdir -p /data && chown irc /data
USER irc
ENV IRC_HOME=/data
EXPOSE 8000
CMD ["irc", "serve", "--no-worker", "--host", "0.0.0.0"]
