# One image for the API and every worker; the command picks the role (see docker-compose.yml).
FROM python:3.11-slim-bookworm
# libllvm19: Mitsuba's llvm_ad_rgb for face renders (bookworm's default LLVM 15 aborts on their BSDF).
RUN apt-get update && apt-get install -y --no-install-recommends binutils libusb-1.0-0 curl libllvm19 \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /app
COPY pyproject.toml README.md ./
COPY microgeo ./microgeo
COPY api ./api
COPY workers ./workers
COPY services ./services
COPY capture_agent ./capture_agent
# The face-landmark model (region masks of imported scans) is taken from MediaPipe's wheel into
# /usr/local/share/microgeo (services/landmarks.py; MediaPipe itself is not installed).
RUN pip install --no-cache-dir . \
    && python -m services.landmarks install-model \
    && useradd --system --uid 10001 --home-dir /data --shell /usr/sbin/nologin microgeo \
    && mkdir -p /data && chown microgeo:microgeo /data
ENV MICROGEO_HOME=/data
VOLUME /data
# Not root: the API and the workers need nothing but their home (the volume).
USER microgeo
EXPOSE 8000
CMD ["microgeo", "serve", "--host", "0.0.0.0", "--port", "8000"]
