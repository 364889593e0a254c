# One image for every service; the command picks the service.  For a GPU host build with
#   docker build --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cu128 -f deploy/Dockerfile .
FROM python:3.11-slim
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
WORKDIR /app
RUN apt-get update && apt-get install -y --no-install-recommends libgl1 libglib2.0-0 && rm -rf /var/lib/apt/lists/*
COPY requirements.txt pyproject.toml ./
RUN pip install --no-cache-dir --extra-index-url ${TORCH_INDEX} -r requirements.txt
COPY shared ./shared
COPY services ./services
COPY eyesurg ./eyesurg
COPY models ./models
COPY deploy ./deploy
RUN pip install --no-cache-dir --no-deps -e .
ENTRYPOINT ["eyesurg"]
