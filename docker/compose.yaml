# N PX4 SITL vehicles (SIH, no Gazebo), a Mosquitto broker and the bridge.
#   docker-compose -f docker/compose.yaml up --build
# PX4 SITL instance i has MAV_SYS_ID i+1 and sends MAVLink to UDP 14540+i on
# localhost, so every service shares the host network. Add px4-3, px4-4, ...
# by copying a service and raising the instance number; add one --vehicle
# per instance to the bridge's command.
version: "3.8"   # docker-compose 1.x needs it; Compose v2 ignores it

x-px4: &px4
  image: px4io/px4-sitl:latest        # the PX4 project's published SITL (SIH) image
  network_mode: host
  restart: "no"

# homes at the ifac2022 start positions (5, 0.5), (7.5, 0.5), (10, 0.5) m of the field frame
services:
  px4-0:
    <<: *px4
    command: ["-i", "0"]
    environment: {PX4_SIM_MODEL: sihsim_quadx, PX4_HOME_LAT: "44.5905605", PX4_HOME_LON: "7.4917300", PX4_HOME_ALT: "300"}
  px4-1:
    <<: *px4
    command: ["-i", "1"]
    environment: {PX4_SIM_MODEL: sihsim_quadx, PX4_HOME_LAT: "44.5905605", PX4_HOME_LON: "7.4917614", PX4_HOME_ALT: "300"}
  px4-2:
    <<: *px4
    command: ["-i", "2"]
    environment: {PX4_SIM_MODEL: sihsim_quadx, PX4_HOME_LAT: "44.5905605", PX4_HOME_LON: "7.4917929", PX4_HOME_ALT: "300"}

  mosquitto:
    image: eclipse-mosquitto:2
    network_mode: host
    volumes:
      - ./mosquitto.conf:/mosquitto/config/mosquitto.conf:ro

  bridge:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    network_mode: host
    depends_on: [px4-0, px4-1, px4-2, mosquitto]
    volumes:
      - ../runs:/home/bridge/runs
      - ./mission.toml:/home/bridge/mission.toml:ro
    # PX4 SITL's default failsafes (offboard loss to Position, ...) are risky for a fleet, and `fly` refuses
    # them: --set-params writes the recommended values on each instance (reported in the preflight), as a
    # user would on real vehicles (--accept-risk would fly with the defaults, reported)
    command: ["fly", "/home/bridge/mission.toml",
              "--vehicle", "udpin://0.0.0.0:14540",
              "--vehicle", "udpin://0.0.0.0:14541",
              "--vehicle", "udpin://0.0.0.0:14542",
              "--set-params",
              "--out", "/home/bridge/runs/sitl"]
