"""Human review of captions: verdicts as data in the store, the quality they measure, the review page.

* :mod:`~poutine_label.review.records`: the strict model of one verdict and its ``reviews`` rows
  (append-only parts, one fsynced part per verdict);
* :mod:`~poutine_label.review.draw`: the seeded, stratified draw of captions to review;
* :mod:`~poutine_label.review.quality`: accuracy with Wilson intervals, rule precision, Cohen's kappa;
* :mod:`~poutine_label.review.server`: the local review page (Starlette on uvicorn, the ``review``
  extra), imported only by ``poutine-label review``.

Nothing here imports the server: the store API, the export and ``inspect quality`` need only the
base install.
"""
