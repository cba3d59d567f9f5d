# Round-robin HTTP proxy in front of the replicas: Debian's HAProxy on the same base image.
ARG BASE_IMAGE=debian:bookworm-slim
FROM ${BASE_IMAGE}
RUN apt-get update \
 && apt-get install -y --no-install-recommends haproxy \
 && rm -rf /var/lib/apt/lists/*
COPY haproxy.cfg 503.http /etc/haproxy/
RUN haproxy -c -f /etc/haproxy/haproxy.cfg -dr
USER haproxy
EXPOSE 8080
ENTRYPOINT ["haproxy", "-db", "-f", "/etc/haproxy/haproxy.cfg"]
