# fleet-bridge: the bridge and its emulator, for the compose file beside it or on its own.
FROM python:3.11-slim-bookworm

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 MPLBACKEND=Agg
WORKDIR /app

# libexpat for GDAL in the rasterio wheel, libgomp for OpenCV
RUN apt-get update \
    && apt-get install -y --no-install-recommends libexpat1=2.5.* libgomp1=12.2.* \
    && rm -rf /var/lib/apt/lists/*

COPY pyproject.toml README.md ./
COPY mission ./mission
COPY sim ./sim
COPY fleet_bridge ./fleet_bridge
RUN pip install --no-cache-dir . \
    && useradd --create-home --uid 1000 bridge
USER 1000
WORKDIR /home/bridge
# the numba kernels (the tick's, the planner's vehicle response), compiled once here into ~/.cache/numba
# (site-packages is not this user's to write)
RUN python -c "import mission.coverage.controller, mission.vehicle.response, sim.vehicle"

ENTRYPOINT ["fleet-bridge"]
CMD ["demo", "--out", "/home/bridge/runs/demo"]
