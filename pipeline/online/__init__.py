"""Online mode: sweep in, forecast out (``dogmflow online``; :class:`OnlineForecaster`)."""

from .forecaster import Forecast, OnlineForecaster, StepResult
from .latency import LatencyLog

__all__ = ["Forecast", "LatencyLog", "OnlineForecaster", "StepResult"]
