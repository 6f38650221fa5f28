# A Zenoh router and an ActProbe sidecar joined to it. Robots connect to the router:
#   ProbeClient(connect="tcp/<host>:7447", mode="client")   # behind a router (deploy/README.md)
#   docker compose -f deploy/compose.yaml up --build
# NOT SECURED: the router below is plain TCP with no authentication or access control, published
# on every interface of the host, so anyone who reaches port 7447 can speak for any robot and read
# every score. For links that leave a trusted machine use `actprobe secure init` (TLS, identities,
# the per-robot ACL: docs/security.md), mount the generated router/ and sidecars/<name>/ folders,
# and give the sidecar "--zenoh-config", "/etc/actprobe/secure/sidecars/<name>/zenoh.json5"
# instead of its --listen/--connect (the shipped actprobe.toml names no listen endpoint).
services:
  router:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/zenoh-router.json5"]
    volumes:
      - ./zenoh-router.json5:/etc/zenoh/zenoh-router.json5:ro
    ports:
      - "7447:7447"
    restart: unless-stopped

  sidecar:
    build:
      context: ..
      dockerfile: deploy/Dockerfile
    # a peer on the container network, joined to the router
    command: ["--listen", "tcp/0.0.0.0:7448", "--connect", "tcp/router:7447"]
    # the image serves the default model pip installed with the package; another model: mount it
    # and add "--model", "/opt/models/NAME" to the command
    volumes:
      - actprobe-logs:/var/lib/actprobe/logs
    depends_on:
      - router
    restart: unless-stopped
    stop_signal: SIGTERM

volumes:
  actprobe-logs:
