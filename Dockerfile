# needle-console on the simulated plant. No Docker engine runs on the dev machines;
# the install step is `make install`, the same command CI runs through `make test`.
FROM python:3.11-slim
RUN apt-get update && apt-get install -y --no-install-recommends make && rm -rf /var/lib/apt/lists/*
WORKDIR /app
COPY . /app
RUN make install PYTHON=python3.11
# Only the API is exposed: the viser console binds loopback inside the container and browsers
# reach it through the API at /console/ (token exchanged once for a session cookie).
EXPOSE 8000
# Beyond loopback the CLI refuses to start without an explicit supervisor token, the host names
# clients use, and TLS (or an explicit --insecure-http), e.g.:
#   docker run -p 8000:8000 -e NEEDLE_CONSOLE_TOKEN=... -e NEEDLE_CONSOLE_ALLOWED_HOSTS=console.lab.example \
#     -e NEEDLE_CONSOLE_TLS_CERT=/certs/cert.pem -e NEEDLE_CONSOLE_TLS_KEY=/certs/key.pem -v $PWD/certs:/certs:ro IMAGE
# Tokens and login links are written to /app/data/tokens.json (mode 0600), never to the log.
CMD [".venv/bin/needle-console", "run", "--host", "0.0.0.0"]
