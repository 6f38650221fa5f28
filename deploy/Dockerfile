# ActProbe sidecar image (CPU). Build from the repository root:
#   docker build -f deploy/Dockerfile -t actprobe-sidecar .
FROM python:3.11-slim
ENV PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
WORKDIR /opt/actprobe
# CPU-only torch wheel keeps the image small
RUN pip install --index-url https://download.pytorch.org/whl/cpu "torch>=2.2,<=2.14.1"
COPY . /opt/actprobe
# server: the sidecar; embed: the sentence embedder the shipped default model needs
RUN pip install ".[server,embed]"
COPY deploy/actprobe.toml /etc/actprobe/actprobe.toml
RUN useradd --system --home /var/lib/actprobe actprobe && mkdir -p /var/lib/actprobe/logs && chown -R actprobe /var/lib/actprobe
USER actprobe
VOLUME ["/var/lib/actprobe/logs"]
EXPOSE 7447
ENTRYPOINT ["actprobe", "serve", "--config", "/etc/actprobe/actprobe.toml"]
# in a container, listen on all interfaces of the container network (plain TCP, no
# authentication: a secure fleet's sidecar is run with --zenoh-config FILE instead, docs/security.md)
CMD ["--listen", "tcp/0.0.0.0:7447"]
