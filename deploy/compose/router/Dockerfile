# A stand-in for the official `eclipse/zenoh` image on hosts that cannot pull it (no registry):
# `crossllm serve router` (a Python Zenoh session in router mode is a real router) behind zenohd's
# command line (zenohd.py). deploy/compose/e2e.sh builds it FROM the project's image and tags it
# with the name docker-compose.yml's `zenoh` service uses; Docker users pull the real one.
#
#   podman build --build-arg CROSSLLM_IMAGE=crossllm:latest -t docker.io/eclipse/zenoh:1.10.2 deploy/compose/router
ARG CROSSLLM_IMAGE=crossllm:latest
# hadolint ignore=DL3006
FROM ${CROSSLLM_IMAGE}

COPY zenohd.py /opt/zenohd/zenohd.py

EXPOSE 7447
ENTRYPOINT ["python", "/opt/zenohd/zenohd.py"]
CMD ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting", "--rest-http-port", "none"]
