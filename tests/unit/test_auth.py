"""Token roles."""

from backend.api.auth import Role, TokenTable


def test_roles():
    t = TokenTable(operator_token="o" * 20, supervisor_token="s" * 20)
    assert t.roles("o" * 20) == {Role.OPERATOR}
    assert t.roles("s" * 20) == {Role.OPERATOR, Role.SUPERVISOR}
    assert t.roles("x" * 20) == frozenset() and t.roles(None) == frozenset() and t.roles("") == frozenset()
    assert t.primary_role("s" * 20) is Role.SUPERVISOR
