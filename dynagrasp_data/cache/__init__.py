"""Frozen base policies run over the datasets: fine-tuning them (``finetune-base``) and caching their chunks into the
chunk store (``cache-chunks``, :mod:`dynagrasp_data.stores.chunks`)."""
