"""Training DeformNet on splits made by ``sft generate`` (``sft train``)."""
