# A plant's fleet in containers: the Zenoh router, two service instances and the simulated
# plant, with the TLS, mutual authentication and access control of deploy/zenoh/. Each
# service runs what its systemd unit runs (tests/e2e/test_deploy_kit.py checks it).
#
# Before the first `docker compose -f deploy/compose.yaml up` (or podman compose):
#   deploy/pki/make-certs.sh -o deploy/pki/out -r main -H zenohd.plant.local \
#       -s diag-1 -s diag-2 -a plant-1
#   printf 'write-token-of-your-choice\n' > deploy/tokens   (mode 0640)
# deploy/plant.toml lists the simulated actuators.
# The REST APIs are published on the host's loopback only: diag-1 on 8080, diag-2 on 8081;
# either answers for every actuator of the fleet.
name: standstill

x-standstill: &standstill
  image: standstill:latest
  restart: on-failure
  stop_signal: SIGINT
  read_only: true
  tmpfs: [/tmp]
  security_opt: ["no-new-privileges:true"]
  networks: [plant]

services:
  router:
    <<: *standstill
    build: { context: .., dockerfile: deploy/Containerfile }
    user: standstill-router
    working_dir: /var/lib/standstill-router
    command: ["router", "-c", "/etc/standstill/zenoh/router.json5"]
    stop_grace_period: 10s
    hostname: zenohd.plant.local
    networks:
      plant: { aliases: [zenohd.plant.local] }
    volumes:
      - ./zenoh/router.json5:/etc/standstill/zenoh/router.json5:ro
      - ./pki/out/ca.crt:/etc/standstill/pki/ca.crt:ro
      - ./pki/out/router-main.crt:/etc/standstill/pki/router.crt:ro
      - ./pki/out/router-main.key:/etc/standstill/pki/router.key:ro
      - router-state:/var/lib/standstill-router

  diag-1:
    <<: *standstill
    user: standstill
    working_dir: /var/lib/standstill/diag-1
    env_file: [standstill.env]
    environment:
      MPLCONFIGDIR: /tmp
      STANDSTILL_HTTP__HOST: 0.0.0.0  # inside the container; published on loopback below
    command: ["serve", "-c", "/etc/standstill/zenoh/service.json5",
              "--settings", "/etc/standstill/service.toml", "--instance", "diag-1",
              "--cfg", 'transport/link/tls/connect_certificate:"/etc/standstill/pki/service-diag-1.crt"',
              "--cfg", 'transport/link/tls/connect_private_key:"/etc/standstill/pki/service-diag-1.key"']
    stop_grace_period: 30s
    depends_on: [router]
    ports: ["127.0.0.1:8080:8080"]
    volumes:
      - ./zenoh/service.json5:/etc/standstill/zenoh/service.json5:ro
      - ./service.toml:/etc/standstill/service.toml:ro
      - ./tokens:/etc/standstill/tokens:ro
      - ./pki/out/ca.crt:/etc/standstill/pki/ca.crt:ro
      - ./pki/out/service-diag-1.crt:/etc/standstill/pki/service-diag-1.crt:ro
      - ./pki/out/service-diag-1.key:/etc/standstill/pki/service-diag-1.key:ro
      - diag-1-state:/var/lib/standstill/diag-1

  diag-2:
    <<: *standstill
    user: standstill
    working_dir: /var/lib/standstill/diag-2
    env_file: [standstill.env]
    environment:
      MPLCONFIGDIR: /tmp
      STANDSTILL_HTTP__HOST: 0.0.0.0
    command: ["serve", "-c", "/etc/standstill/zenoh/service.json5",
              "--settings", "/etc/standstill/service.toml", "--instance", "diag-2",
              "--cfg", 'transport/link/tls/connect_certificate:"/etc/standstill/pki/service-diag-2.crt"',
              "--cfg", 'transport/link/tls/connect_private_key:"/etc/standstill/pki/service-diag-2.key"']
    stop_grace_period: 30s
    depends_on: [router]
    ports: ["127.0.0.1:8081:8080"]
    volumes:
      - ./zenoh/service.json5:/etc/standstill/zenoh/service.json5:ro
      - ./service.toml:/etc/standstill/service.toml:ro
      - ./tokens:/etc/standstill/tokens:ro
      - ./pki/out/ca.crt:/etc/standstill/pki/ca.crt:ro
      - ./pki/out/service-diag-2.crt:/etc/standstill/pki/service-diag-2.crt:ro
      - ./pki/out/service-diag-2.key:/etc/standstill/pki/service-diag-2.key:ro
      - diag-2-state:/var/lib/standstill/diag-2

  plant:
    <<: *standstill
    user: standstill-plant
    working_dir: /var/lib/standstill-plant
    environment:
      NUMBA_CACHE_DIR: /var/lib/standstill-plant/numba-cache
    command: ["plant", "-c", "/etc/standstill/zenoh/adapter.json5",
              "--plant", "/etc/standstill/plant.toml"]
    stop_grace_period: 10s
    depends_on: [router]
    volumes:
      - ./zenoh/adapter.json5:/etc/standstill/zenoh/adapter.json5:ro
      - ./plant.toml:/etc/standstill/plant.toml:ro
      - ./pki/out/ca.crt:/etc/standstill/pki/ca.crt:ro
      - ./pki/out/adapter-plant-1.crt:/etc/standstill/pki/adapter.crt:ro
      - ./pki/out/adapter-plant-1.key:/etc/standstill/pki/adapter.key:ro
      - plant-state:/var/lib/standstill-plant

volumes:
  router-state: {}
  diag-1-state: {}
  diag-2-state: {}
  plant-state: {}

networks:
  plant: {}
