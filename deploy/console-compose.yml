# N replicas of the console behind nginx, for a class larger than one machine's cores.
#
#   export AUV_CONSOLE_TOKEN=$(python3 -c "import secrets; print(secrets.token_urlsafe(16))")
#   docker compose -f deploy/console-compose.yml up -d --build --scale console=4
#   # participants open http://THIS-MACHINE:8080/?token=$AUV_CONSOLE_TOKEN
#   docker compose -f deploy/console-compose.yml down
#
# Each replica is one worker on one core (--workers 1, cpus: 1) with its own cap and
# waiting line (--max-sessions); nginx sends each new tab to the replica with the fewest
# open connections. After changing --scale, restart nginx so that it sees every replica:
#   docker compose -f deploy/console-compose.yml restart nginx
# The cap is per replica (nginx knows nothing of sessions): set --max-sessions to what one
# core holds at real time (docs/workshop.md, section 9); the class's total is replicas x cap.
# Sizing and per-replica caps: docs/workshop.md, section 6.
name: auv-console

services:
  console:
    image: auv-console:latest
    build:
      context: ..
      dockerfile: Dockerfile
    command: ["auv-console", "--host", "0.0.0.0", "--port", "8080", "--workers", "1",
              "--max-sessions", "8"]
    environment:
      AUV_CONSOLE_TOKEN: ${AUV_CONSOLE_TOKEN:?set AUV_CONSOLE_TOKEN (see the top of this file)}
    deploy:
      replicas: 2
      resources:
        limits:
          cpus: "1.0"
          memory: 1g
    restart: unless-stopped
    # the image's HEALTHCHECK polls /healthz

  nginx:
    image: nginx:1.27-alpine
    ports:
      - "8080:8080"
    volumes:
      - ./nginx-console.conf:/etc/nginx/conf.d/default.conf:ro
    depends_on:
      console:
        condition: service_healthy
    restart: unless-stopped
