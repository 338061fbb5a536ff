# Workshop image: the mission console on http://<host>:8080/ (set AUV_CONSOLE_TOKEN)
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_ROOT_USER_ACTION=ignore

RUN useradd --create-home --uid 10001 --shell /usr/sbin/nologin auv

WORKDIR /app
COPY . /app
# Installs the auv-sim and auv-console scripts and static/* into share/auv-diver-console/static.
RUN pip install --no-cache-dir /app

USER 10001
# numba's cache of the step's kernels, in the user's home: each worker would compile them (5 s)
RUN python -c "from sim.loop import load_kernels; load_kernels()"
EXPOSE 8080
HEALTHCHECK --interval=30s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8080/healthz', timeout=4)"]
CMD ["auv-console", "--host", "0.0.0.0", "--port", "8080"]
