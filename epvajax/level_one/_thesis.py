"""Values the thesis reports, in one place (used by the CLI, tests and experiments).

Chapter 2, Sec. 2.4.2 (4-valve head): the responses the text describes for the operating
matrix of Tables 2.1-2.2. Keys are ``(supply_psi, period_ms, duty, lag_ms)``; values are
``(peak lift mm, rising time ms)``, ``None`` where the text gives no number. At 40 psi the
text says of all six figures: "The response rising time of the valve varies from 4ms to
6ms. The maximum valve lift is around 8mm for the response with 5ms delay and 6mm for the
response with 3ms delay"; the 24 ms points at 40 psi are reported beside these, not
calibrated to them.
"""

CH2_REPORTED = {
    (30.0, 100.0, 0.30, 5.0): (6.0, 6.0),
    (30.0, 100.0, 0.30, 3.0): (3.8, 5.0),
    (30.0, 40.0, 0.30, 5.0): (6.0, 6.0),
    (30.0, 40.0, 0.30, 3.0): (4.0, 5.0),
    (30.0, 24.0, 0.30, 5.0): (5.0, 6.0),
    (30.0, 24.0, 0.30, 3.0): (4.0, 5.0),
}
for _duty in (0.30, 0.25):
    for _per in (100.0, 40.0):
        CH2_REPORTED[(40.0, _per, _duty, 5.0)] = (8.0, None)
        CH2_REPORTED[(40.0, _per, _duty, 3.0)] = (6.0, None)

#: Rising-time band the text gives for all 40 psi responses, ms.
CH2_RISE_40PSI_MS = (4.0, 6.0)
