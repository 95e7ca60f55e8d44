// The login page: POST /api/auth/login, then on to `next` (same-site paths only) or /live.
import { ApiError, api, safeNext } from "/static/app.js";

const form = document.querySelector('[data-testid="login-form"]');
const error = document.querySelector('[data-testid="login-error"]');
const submit = document.querySelector('[data-testid="login-submit"]');
const next = safeNext(new URLSearchParams(location.search).get("next"));

function showError(text) {
  error.textContent = text;
  error.hidden = false;
}

form.addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const username = form.username.value.trim();
  const password = form.password.value;
  if (!username || !password) {
    showError("Enter a username and a password.");
    return;
  }
  error.hidden = true;
  submit.disabled = true;
  try {
    await api("/api/auth/login", { method: "POST", body: { username, password }, allow401: true });
    location.replace(next);
  } catch (err) {
    if (!(err instanceof ApiError)) throw err;
    if (err.status === 401) {
      showError(`${err.detail || "Wrong username or password."}`);
      form.password.value = "";
      form.password.focus();
    } else if (err.status === 429) {
      const wait = Number(err.retryAfter);
      const said = /try again/i.test(err.detail ?? "");
      const again =
        !said && Number.isFinite(wait) && wait > 0 ? ` Try again in ${Math.ceil(wait)} s.` : "";
      showError(`Too many login attempts: ${err.detail}${again}`);
    } else {
      showError(err.message);
    }
  } finally {
    submit.disabled = false;
  }
});

// Already logged in (a valid cookie): go straight on.
api("/api/auth/me", { allow401: true }).then(
  () => location.replace(next),
  () => {},
);
