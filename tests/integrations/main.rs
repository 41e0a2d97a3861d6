//! The integrations against real or faked counterparts and the `gaze serve` binary
//! (`common::Gaze`): Home Assistant over MQTT with a real Mosquitto (`mqtt`), outbound
//! webhooks (`webhooks`), the chat bots against local fakes of Telegram, Slack and Discord
//! (`chat_*`), the broker and node id the container ships (`container_mqtt`), the snippets of docs/home-assistant.md (`home_assistant_doc`), and a real Home Assistant
//! core with Mosquitto and gaze (`home_assistant_real`: Home Assistant 2024.3.3 from
//! scripts/ha-venv.sh).

#[path = "../common/mod.rs"]
mod common;

mod chat_slack_discord;
mod chat_telegram;
mod container_mqtt;
mod home_assistant_doc;
mod home_assistant_real;
mod mqtt;
mod webhooks;
