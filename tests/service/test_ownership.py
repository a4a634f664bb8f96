"""The ownership rule without a network: rendezvous hashing, pins, and :func:`decide`."""

from __future__ import annotations

from collections import Counter

import pytest

from service.engine.ownership import Claim, MemberInfo, decide, matches, outranks, owner_of

AIDS = [f"ax-{i:03d}" for i in range(600)]
A, B, C = MemberInfo("diag-a"), MemberInfo("diag-b"), MemberInfo("diag-c")


def test_rendezvous_spreads_evenly_and_moves_only_the_dead_members_share() -> None:
    three = {a: owner_of(a, [A, B, C]) for a in AIDS}
    counts = Counter(three.values())
    assert set(counts) == {"diag-a", "diag-b", "diag-c"}
    assert all(150 <= n <= 250 for n in counts.values()), counts  # 200 ± 50 of 600
    two = {a: owner_of(a, [A, C]) for a in AIDS}
    moved = [a for a in AIDS if two[a] != three[a]]
    # only diag-b's actuators move, and they spread over both survivors
    assert sorted(moved) == sorted(a for a in AIDS if three[a] == "diag-b")
    assert {two[a] for a in moved} == {"diag-a", "diag-c"}
    # the order members are seen in does not matter
    assert all(owner_of(a, [C, B, A]) == three[a] for a in AIDS)


def test_pins_win_while_their_instance_lives_and_serve_selectors_exclude() -> None:
    line1 = MemberInfo("diag-a", pin=("line1-$*",))
    only2 = MemberInfo("diag-c", serve=("line2-$*",))
    assert matches("line1-$*", "line1-press") and not matches("line1-$*", "line2-press")
    assert all(owner_of(f"line1-{i}", [line1, B, only2]) == "diag-a" for i in range(50))
    assert {owner_of(f"line1-{i}", [B, only2]) for i in range(50)} == {"diag-b"}
    assert {owner_of(f"line2-{i}", [B, only2]) for i in range(50)} == {"diag-b", "diag-c"}
    assert owner_of("line1-x", [only2]) is None  # nobody serves it
    # pairwise: a pinned member outranks, whatever the hash says
    assert all(outranks(f"line1-{i}", line1, B) for i in range(50))
    assert not any(outranks(f"line1-{i}", B, line1) for i in range(50))


def _mine(me: MemberInfo, others: list[MemberInfo]) -> str:
    return next(a for a in AIDS if owner_of(a, [me, *others]) == me.instance)


def test_an_owner_claims_then_drives_only_after_settling_alone() -> None:
    aid = _mine(A, [B])
    members = {"diag-a": A, "diag-b": B}
    d = decide(aid, A, members, [], None, present=True, running=False, busy=False,
               settle_s=1.0, now=10.0)
    assert d.claim and not d.drivable and d.wake_at == 11.0
    claim = Claim(aid, 10.0)
    d = decide(aid, A, members, [], claim, present=True, running=False, busy=False,
               settle_s=1.0, now=10.5)
    assert not d.drivable and d.wake_at == 11.0 and not d.withdraw
    d = decide(aid, A, members, [], claim, present=True, running=False, busy=False,
               settle_s=1.0, now=11.0)
    assert d.drivable
    # not the owner, or the actuator is absent: no claim
    other = _mine(B, [A])
    assert not decide(other, A, members, [], None, present=True, running=False, busy=False,
                      settle_s=1.0, now=10.0).claim
    assert not decide(aid, A, members, [], None, present=False, running=False, busy=False,
                      settle_s=1.0, now=10.0).claim


def test_two_claimants_see_each_other_and_only_the_outranked_one_withdraws() -> None:
    aid = _mine(A, [B])
    members = {"diag-a": A, "diag-b": B}
    both = {"diag-a": Claim(aid, 0.0), "diag-b": Claim(aid, 0.0)}
    da = decide(aid, A, members, ["diag-b"], both["diag-a"], present=True, running=False,
                busy=False, settle_s=1.0, now=5.0)
    db = decide(aid, B, members, ["diag-a"], both["diag-b"], present=True, running=False,
                busy=False, settle_s=1.0, now=5.0)
    assert not da.withdraw and not da.drivable  # the winner waits until it is alone
    assert db.withdraw and db.winner == "diag-a" and not db.drivable
    # a member not described yet is ranked by its id alone: the same answer on both sides
    da2 = decide(aid, A, {}, ["diag-b"], both["diag-a"], present=True, running=False,
                 busy=False, settle_s=1.0, now=5.0)
    assert not da2.withdraw


def test_a_running_check_keeps_the_lease_until_it_ends() -> None:
    """A joining owner waits: actuators move only between checks."""
    aid = _mine(B, [A])  # B outranks A here
    members = {"diag-a": A, "diag-b": B}
    held = Claim(aid, 0.0)
    d = decide(aid, A, members, ["diag-b"], held, present=True, running=True, busy=True,
               settle_s=1.0, now=5.0)
    assert not d.withdraw and not d.drivable
    d = decide(aid, A, members, ["diag-b"], held, present=True, running=False, busy=True,
               settle_s=1.0, now=6.0)
    assert d.withdraw and d.winner == "diag-b"  # its queued check goes to B
    # B, the stronger, neither drives nor withdraws while A's lease is there
    d = decide(aid, B, members, ["diag-a"], Claim(aid, 4.0), present=True, running=False,
               busy=False, settle_s=1.0, now=6.0)
    assert not d.withdraw and not d.drivable


def test_a_non_owner_keeps_serving_until_the_owner_claims() -> None:
    """After a failover the survivor keeps the actuator until its owner comes back and
    claims it; it does not let it go unserved in between."""
    aid = _mine(B, [A])
    members = {"diag-a": A, "diag-b": B}
    held = Claim(aid, 0.0)
    d = decide(aid, A, members, [], held, present=True, running=False, busy=False,
               settle_s=1.0, now=5.0)
    assert d.drivable and not d.withdraw
    d = decide(aid, A, members, [], held, present=False, running=False, busy=False,
               settle_s=1.0, now=5.0)
    assert d.withdraw  # the actuator went away
    d = decide(aid, A, members, [], held, present=True, running=False, busy=False,
               settle_s=1.0, now=5.0, closing=True)
    assert d.withdraw


@pytest.mark.parametrize("n", [2, 3, 5])
def test_every_pair_agrees_on_who_withdraws(n: int) -> None:
    """Whatever each one knows of the others, of any two holders exactly one withdraws."""
    ms = [MemberInfo(f"diag-{i}") for i in range(n)]
    for aid in AIDS[:100]:
        for x in ms:
            for y in ms:
                if x is y:
                    continue
                dx = decide(aid, x, {}, [y.instance], Claim(aid, 0.0), present=True,
                            running=False, busy=False, settle_s=1.0, now=2.0)
                dy = decide(aid, y, {}, [x.instance], Claim(aid, 0.0), present=True,
                            running=False, busy=False, settle_s=1.0, now=2.0)
                assert dx.withdraw != dy.withdraw
                assert not dx.drivable and not dy.drivable
