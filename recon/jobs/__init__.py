"""The runners: many scans in a batch (:mod:`recon.jobs.batch`, each in a fresh process,
:mod:`recon.jobs._worker`, with live progress, :mod:`recon.jobs.progress`), a resolution sweep
(:mod:`recon.jobs.sweep`) and one large scan in tiles (:mod:`recon.jobs.tiles`), on one machine or
a Dask cluster.  What they draw and write for people (renders, plots, pages) is in
:mod:`recon.report`."""
