"""Token roles and principals (backend/api/auth.py)."""

import pytest

from backend.api.auth import Role, TokenTable


def test_roles():
    t = TokenTable(operator_token="o" * 20, supervisor_token="s" * 20, observer_token="w" * 20)
    assert t.roles("w" * 20) == {Role.OBSERVER}
    assert t.roles("o" * 20) == {Role.OPERATOR, Role.OBSERVER}
    assert t.roles("s" * 20) == {Role.OPERATOR, Role.SUPERVISOR, Role.OBSERVER}
    assert t.roles("x" * 20) == frozenset() and t.roles(None) == frozenset() and t.roles("") == frozenset()
    assert t.primary_role("s" * 20) is Role.SUPERVISOR and t.primary_role("w" * 20) is Role.OBSERVER


def test_the_audit_id_names_a_token_without_revealing_it():
    t = TokenTable(operator_token="o" * 20, supervisor_token="s" * 20)
    who = t.principal("o" * 20)
    assert who.role is Role.OPERATOR and who.token_id.startswith("operator:") and len(who.token_id) == 17
    assert "o" * 8 not in who.token_id and who.token_id == t.principal("o" * 20).token_id


def test_one_token_for_two_roles_is_refused():
    with pytest.raises(ValueError, match="own token"):
        TokenTable(operator_token="s" * 20, supervisor_token="s" * 20)
