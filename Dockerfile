# needle-console on the simulated plant. No Docker engine runs on the dev machines;
# the install step is `make install`, the same command CI runs through `make test`.
FROM python:3.11-slim
RUN apt-get update && apt-get install -y --no-install-recommends make && rm -rf /var/lib/apt/lists/*
WORKDIR /app
COPY . /app
RUN make install PYTHON=python3.11
EXPOSE 8000 8080
# Binding beyond loopback requires an explicit token: pass -e NEEDLE_CONSOLE_TOKEN=... (and
# optionally NEEDLE_CONSOLE_OPERATOR_TOKEN); the CLI refuses to start without it.
CMD [".venv/bin/needle-console", "run", "--host", "0.0.0.0"]
