#!/bin/sh
# The image's entry point: `eyesurg ARGS`.  Where the deployment keeps an operator token
# (EYESURG_OPERATOR_TOKEN_FILE, written by the init service), the gateway gets it from there, requires
# it for every command and the log shows the operator link with it.  Everything else (the Zenoh
# identity in EYESURG_ZENOH__CONFIG_FILE, the host's settings) comes from the environment as usual.
set -eu
if [ "${1:-}" = gateway ] && [ -n "${EYESURG_OPERATOR_TOKEN_FILE:-}" ]; then
  if [ ! -s "$EYESURG_OPERATOR_TOKEN_FILE" ]; then
    echo "entrypoint: no operator token in $EYESURG_OPERATOR_TOKEN_FILE (has the init service run?)" >&2
    exit 3
  fi
  EYESURG_OPERATOR_TOKEN="$(cat "$EYESURG_OPERATOR_TOKEN_FILE")"
  EYESURG_REQUIRE_TOKEN=true
  export EYESURG_OPERATOR_TOKEN EYESURG_REQUIRE_TOKEN
  echo "eyesurg-gateway: operator link ${EYESURG_UI_URL:-http://127.0.0.1:8000/}#token=$EYESURG_OPERATOR_TOKEN" \
    "(commands need this token; without it the UI can only watch)"
fi
# The robot service runs on the interpreter that may ask for real-time scheduling (deploy/Dockerfile),
# where the container was granted CAP_SYS_NICE (bit 23 of the bounding set); elsewhere exec would fail.
if [ "${1:-}" = robot ] && [ -x /opt/venv/bin/python-rt ]; then
  bounding="$(sed -n 's/^CapBnd:[[:space:]]*//p' /proc/self/status)"
  if [ $(( (0x$bounding >> 23) & 1 )) -eq 1 ]; then
    exec /opt/venv/bin/python-rt -m eyesurg.cli "$@"
  fi
fi
exec eyesurg "$@"
