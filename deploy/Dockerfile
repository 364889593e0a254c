# The deployment's one image: every service, the router and the deployment's init; the command picks
# which.  Built by deploy/build-images.sh (`make images`) on a Debian base it makes with debootstrap,
# from a staged context (requirements, code, models and, where this machine has one, a CPU torch wheel).
#
#   TORCH=cpu    the CPU build of torch (default; from wheels/ when staged there, else the CPU index)
#   TORCH=cu128  a CUDA build, for the GPU overlay (deploy/compose.gpu.yml)
ARG BASE=eyesurg-base:bookworm

# ---- the virtual environment, built apart so the wheels never reach the final image's layers
FROM ${BASE} AS venv
ARG TORCH=cpu
# The build machine's CA bundle, for pip only (the build may run behind a TLS-inspecting proxy).
COPY pip-ca.pem /tmp/pip-ca.pem
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1 PIP_CERT=/tmp/pip-ca.pem
RUN python3.11 -m venv /opt/venv && /opt/venv/bin/pip install -q pip==26.3.1 setuptools==84.2.1
COPY requirements.txt /tmp/requirements.txt
COPY wheels/ /tmp/wheels/
# The pins less the development tools (tests, linters, type checker, browser driver).
RUN grep -vE '^(hypothesis|import-linter|mypy|playwright|pytest|pytest-timeout|ruff|types-PyYAML)==' \
      /tmp/requirements.txt > /tmp/runtime.txt \
 && if ls /tmp/wheels/torch-*.whl >/dev/null 2>&1; then torch_src="--find-links /tmp/wheels"; \
    else torch_src="--extra-index-url https://download.pytorch.org/whl/${TORCH}"; fi \
 && /opt/venv/bin/pip install -q $torch_src -r /tmp/runtime.txt \
 && /opt/venv/bin/python -c "import torch; v = torch.__version__; print('torch', v); \
assert ('+cpu' in v) == ('${TORCH}' == 'cpu'), v"

# ---- the image
FROM ${BASE}
ARG VERSION=0
LABEL org.opencontainers.image.title="eyesurg" org.opencontainers.image.version="${VERSION}"
ENV PATH=/opt/venv/bin:$PATH VIRTUAL_ENV=/opt/venv PYTHONUNBUFFERED=1 PYTHONDONTWRITEBYTECODE=1 \
    OMP_WAIT_POLICY=PASSIVE EYESURG_CACHE_DIR=/var/cache/eyesurg
# The services run as an unprivileged user; the volumes' mount points are its own, so a new named
# volume (calibration, the deployment's identities) is created writable for it.
RUN useradd --system --uid 10001 --home-dir /app --shell /usr/sbin/nologin eyesurg \
 && mkdir -p /app/calibration /var/cache/eyesurg /run/eyesurg /secrets/router /secrets/robot /secrets/oct /secrets/camera \
      /secrets/inference /secrets/gateway /secrets/observer \
 && chown eyesurg:eyesurg /app/calibration /var/cache/eyesurg /run/eyesurg /secrets/* \
 && chmod 0700 /run/eyesurg /secrets/*
COPY --from=venv /opt/venv /opt/venv
WORKDIR /app
COPY pyproject.toml README.md ./
COPY shared ./shared
COPY services ./services
COPY eyesurg ./eyesurg
COPY deploy ./deploy
COPY models ./models
RUN pip install -q --no-deps --no-build-isolation --no-cache-dir -e . && eyesurg --help >/dev/null
# The robot's interpreter: a copy of Python with the file capability CAP_SYS_NICE (security.capability,
# VFS revision 2, effective), so the unprivileged robot service may put its control loop under the
# real-time FIFO policy.  Only a container granted the capability (cap_add) runs it (deploy/entrypoint.sh).
RUN cp "$(readlink -f /opt/venv/bin/python)" /opt/venv/bin/python-rt \
 && python -c "import os, struct; os.setxattr('/opt/venv/bin/python-rt', 'security.capability', \
struct.pack('<5I', 0x02000001, 1 << 23, 0, 0, 0))"
USER eyesurg
ENTRYPOINT ["/app/deploy/entrypoint.sh"]
CMD ["--help"]
