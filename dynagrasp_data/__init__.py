"""dynagrasp: moving-object manipulation benchmark (DynaGrasp-32), data (DynaGrasp-1600) and DynaWM."""

__version__ = "0.1.0"
