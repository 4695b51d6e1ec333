"""Every registered lobe fitted from its generic start (tests/test_fit_models.py's checks; the
timed suite runs its representatives): without noise to 1e-3, and with 2% noise within three
standard errors.  On a 2-core CPU about 4 minutes with a warm compilation cache (after
`pytest tests`), 15 with an empty one."""
import pytest

from fitbrdf import LOBES
from test_fit_models import check_noisy_recovery, check_recovery


@pytest.mark.parametrize("name", sorted(LOBES))
def test_fit_recovers_every_registered_lobe_from_its_generic_start(name):
    check_recovery(name)


@pytest.mark.parametrize("name", sorted(LOBES))
def test_noisy_fit_of_every_registered_lobe_is_within_three_standard_errors(name):
    # Measured with seed 1 (2026-12-14): the largest |fit - truth| / standard error over the
    # 32 lobes' identifiable parameters was 2.76 (beckmann-conductor's ks); ggx 1.67, disney 2.58.
    check_noisy_recovery(name)
