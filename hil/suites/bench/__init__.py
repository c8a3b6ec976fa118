"""``hil bench``, the latency/jitter suite: cases (``case``), loads and cyclictest (``load``), statistics
(``stats``), figures and tables (``report``), and the suite that runs the cases (``suite``)."""
