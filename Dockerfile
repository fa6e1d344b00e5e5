# gesturestream server image: non-root; on SIGTERM it drains (no new sessions, running ones finish for --drain-grace-s), then sessions get `end`.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
WORKDIR /app
COPY pyproject.toml README.md LICENSE ./
COPY protocol ./protocol
COPY models ./models
COPY server ./server
COPY tools ./tools
COPY training ./training
# librosa's numba cache is written once here (as root, beside the package), not by
# server processes starting together (models/speech/audio_features.warm_librosa_cache).
RUN pip install . \
    && python -c "from gesturestream.models.speech.audio_features import warm_librosa_cache; warm_librosa_cache()" \
    && useradd --create-home --uid 10001 gesturestream
USER gesturestream

# WebSocket + HTTP (/healthz, /metrics) and TCP.
EXPOSE 8765 8766
HEALTHCHECK --interval=10s --timeout=3s CMD python -c "import urllib.request,sys; sys.exit(urllib.request.urlopen('http://127.0.0.1:8765/healthz').status != 200)"
STOPSIGNAL SIGTERM
# Inside a container the server must bind all interfaces to be reachable; publish the
# ports deliberately (docker run -p 127.0.0.1:8765:8765 ...).
ENTRYPOINT ["gesturestream"]
CMD ["serve", "--host", "0.0.0.0"]
