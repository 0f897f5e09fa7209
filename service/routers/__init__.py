"""One router per concern: health, Open Inference Protocol, models, sensors, predict, stream, metrics."""
