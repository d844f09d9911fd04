# A container for mav-ahrs on a companion computer (arm64 or amd64).
#
#   docker build -f deploy/Dockerfile -t mav-ahrs .
#   docker run --rm --network host -v mav-ahrs-state:/var/lib/mav-ahrs mav-ahrs
#   docker run --rm --network host --device /dev/ttyAMA0 -v mav-ahrs-state:/var/lib/mav-ahrs \
#       mav-ahrs --input /dev/ttyAMA0,921600 --out udpout:192.168.1.10:14550
#
# --network host: MAVLink over UDP to and from the router or ground station on the host's addresses
# (or publish the input port: -p 14551:14551/udp). Arguments after the image name go to `mav-ahrs run`;
# the config is /etc/mav-ahrs/mav-ahrs.toml (mount your own over it). State: the /var/lib/mav-ahrs volume.

FROM python:3.11-slim

WORKDIR /src
COPY pyproject.toml README.md ./
COPY mav_ahrs ./mav_ahrs
COPY sitl ./sitl
# The user-level extras (MQTT, serial, plots, log readers, the live view); not the test or bench ones.
RUN pip install --no-cache-dir ".[all]" && rm -rf /src

COPY examples/mav-ahrs.toml /etc/mav-ahrs/mav-ahrs.toml
RUN useradd --system --no-create-home --groups dialout mav-ahrs \
    && mkdir -p /var/lib/mav-ahrs && chown mav-ahrs /var/lib/mav-ahrs
ENV STATE_DIRECTORY=/var/lib/mav-ahrs
VOLUME /var/lib/mav-ahrs
USER mav-ahrs
WORKDIR /var/lib/mav-ahrs

EXPOSE 14551/udp
STOPSIGNAL SIGTERM
ENTRYPOINT ["mav-ahrs", "run", "--config", "/etc/mav-ahrs/mav-ahrs.toml"]
