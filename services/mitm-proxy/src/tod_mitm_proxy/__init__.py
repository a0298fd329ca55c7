"""MITM relay of the PCADS stack: forwards ``cmd/operator`` to ``cmd/vehicle``
transparently and injects false data on the steering wheel angle when an
attack is armed (profiles and triggers in :mod:`tod_mitm_proxy.attacks`).

Importing this package does no work; the composition root is
:mod:`tod_mitm_proxy.service`.
"""
