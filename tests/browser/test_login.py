"""The login page: anonymous pages go to /login, a wrong password is refused with the server's
message, the right one lands on /live; logging out goes back to /login."""

import re

import pytest
from playwright.sync_api import expect

pytestmark = pytest.mark.slow


def test_anonymous_pages_redirect_to_login(page):
    for path in ("/live", "/review"):
        page.goto(path)
        expect(page).to_have_url(re.compile(rf"/login\?next=({re.escape(path)}|%2F{path[1:]})"))
        expect(page.get_by_test_id("login-form")).to_be_visible()


def test_login_wrong_then_right_password(page, server, shot):
    name, password = server.operator
    page.goto("/live")
    expect(page).to_have_url(re.compile(r"/login"))
    page.get_by_test_id("login-username").fill(name)
    shot(page, "login_form", figure="dashboard_login.png")

    page.get_by_test_id("login-password").fill("not-the-password")
    page.get_by_test_id("login-submit").click()
    error = page.get_by_test_id("login-error")
    expect(error).to_be_visible()
    expect(error).not_to_be_empty()
    expect(page).to_have_url(re.compile(r"/login"))
    shot(page, "login_wrong_password")

    page.get_by_test_id("login-password").fill(password)
    page.get_by_test_id("login-submit").click()
    expect(page).to_have_url(re.compile(r"/live$"))
    expect(page.get_by_test_id("user-name")).to_have_text(name)
    expect(page.get_by_test_id("user-role")).to_have_text("operator")

    page.get_by_test_id("logout").click()
    expect(page).to_have_url(re.compile(r"/login"))
    page.goto("/live")
    expect(page).to_have_url(re.compile(r"/login\?next="))
