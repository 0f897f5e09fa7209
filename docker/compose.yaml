# docker compose -f docker/compose.yaml up --build
services:
  tactile-serve:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    ports:
      - "8000:8000"
    environment:
      TACTILE_STORE: /store
      # Mutating endpoints (upload, alias, sensor register/delete) refuse until a key is set.
      TACTILE_API_KEY: ${TACTILE_API_KEY:-}
    volumes:
      - tactile-store:/store
    restart: unless-stopped
volumes:
  tactile-store:
